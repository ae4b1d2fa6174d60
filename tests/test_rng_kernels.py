"""The generator inside compiled kernels (mcrl._core.rng_kernels): xoshiro256** against its published output, the
kernels against their plain-Python twins, and the counts' distribution."""

from __future__ import annotations

import numba as nb
import numpy as np
import pytest
import scipy.stats

from mcrl._core.rng_kernels import (
    TWO_DRAWS_MAX,
    kernel_state,
    next_word,
    uniform_counts_kernel,
    uniform_counts_reference,
    words_reference,
)

# Blackman & Vigna's xoshiro256** from the state (1, 2, 3, 4): its first ten outputs (the reference C code's).
PUBLISHED = [11520, 0, 1509978240, 1215971899390074240, 1216172134540287360, 607988272756665600,
             16172922978634559625, 8476171486693032832, 10595114339597558777, 2904607092377533576]


@nb.njit
def words_kernel(state, k):
    s0, s1, s2, s3 = state[0], state[1], state[2], state[3]
    out = np.empty(k, np.uint64)
    for m in range(k):
        out[m], s0, s1, s2, s3 = next_word(s0, s1, s2, s3)
    return out


def test_the_generator_gives_xoshiro256ss_published_output():
    state = np.array([1, 2, 3, 4], dtype=np.uint64)
    assert [int(w) for w in words_kernel(state, 10)] == PUBLISHED
    assert words_reference(state, 10)[0] == PUBLISHED


@pytest.mark.parametrize("n", [1, 2, 7, 1000, TWO_DRAWS_MAX + 3])
def test_the_counts_kernel_is_its_twin(n):
    state = kernel_state(np.random.default_rng(n))
    counts, after = np.empty(n), state.copy()
    uniform_counts_kernel(counts, after)
    want, want_after = uniform_counts_reference(n, state)
    np.testing.assert_array_equal(counts, want)
    np.testing.assert_array_equal(after, want_after)
    assert counts.sum() == n


def test_the_counts_are_multinomial_with_equal_chances():
    n, n_resamples = 101, 4000
    state = kernel_state(np.random.default_rng(5))
    rows = np.empty((n_resamples, n))
    for row in rows:
        uniform_counts_kernel(row, state)
    totals = rows.sum(axis=0)  # each category's total is Binomial(n * n_resamples, 1 / n)
    assert scipy.stats.chisquare(totals).pvalue > 1e-3
    # one category's count in one resample: mean 1, variance 1 - 1/n, P(0) = (1 - 1/n)^n
    cells = n * n_resamples  # 5 standard errors of each average over the cells (the cells nearly independent)
    assert abs(rows.mean() - 1) < 1e-12
    assert abs(rows.var(axis=0, ddof=1).mean() - (1 - 1 / n)) < 5 * np.sqrt(2 / cells)
    p_zero = (1 - 1 / n) ** n
    assert abs((rows == 0).mean() - p_zero) < 5 * np.sqrt(p_zero * (1 - p_zero) / cells)


def test_a_kernel_state_is_never_zero_and_follows_the_generator():
    a, b = kernel_state(np.random.default_rng(3)), kernel_state(np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    assert a.dtype == np.uint64 and a.any()
