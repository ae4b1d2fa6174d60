"""The uniform matrices that drive episodes: independent, antithetic pairs, and scrambled Sobol points.

Row ``i`` drives episode ``i`` (see :mod:`mcrl.variance._episodes`); each row is uniform on ``[0, 1)^d``, so every
episode is distributed as a plain one and every estimate stays unbiased. What changes is the dependence between rows:

* antithetic (Hammersley & Morton 1956; Glasserman 2004, section 4.2): rows ``2j`` and ``2j + 1`` are ``u`` and
  ``1 - u``. The pair mean has variance ``sigma^2 (1 + rho) / 2`` with ``rho`` the correlation of the two returns: it
  helps when the return is (close to) monotone in the uniforms, and hurts when ``rho > 0``;
* randomised quasi-Monte Carlo (Owen 1997): ``m`` points of a Sobol sequence with a random linear matrix scramble
  and digital shift (``scipy.stats.qmc.Sobol(scramble=True)``), each point uniform, the set far more even than
  independent draws. Independent scramblings are independent replications, which gives an honest standard error.
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy.stats import qmc

from mcrl.variance._episodes import BELOW_ONE


def independent_uniforms(gen: np.random.Generator, n: int, d: int) -> np.ndarray:
    """float64 ``[n, d]`` independent uniforms."""
    return gen.random((n, d))


def antithetic_uniforms(gen: np.random.Generator, n_pairs: int, d: int) -> np.ndarray:
    """float64 ``[2 n_pairs, d]``: rows ``u_0, 1 - u_0, u_1, 1 - u_1, ...`` (clipped below 1)."""
    u = gen.random((n_pairs, d))
    out = np.empty((2 * n_pairs, d))
    out[0::2] = u
    out[1::2] = np.minimum(1.0 - u, BELOW_ONE)
    return out


def sobol_uniforms(seed: np.random.SeedSequence, m: int, d: int) -> np.ndarray:
    """float64 ``[m, d]``: the first ``m`` points of a scrambled Sobol sequence, the scramble drawn from ``seed``.

    Sobol points are balanced for ``m`` a power of 2; other ``m`` stay uniform point by point (unbiased) and scipy's
    balance warning is silenced.
    """
    if d == 0:
        return np.zeros((m, 0))
    sampler = qmc.Sobol(d, scramble=True, rng=np.random.Generator(np.random.PCG64(seed)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        points = sampler.random(m)
    return np.minimum(points, BELOW_ONE)
