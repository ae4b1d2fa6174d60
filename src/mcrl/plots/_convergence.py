"""Figures of the convergence diagnostics (:mod:`mcrl.diagnostics._convergence`), written as PNG files by
``mcrl diagnose``.

* ``convergence_curve.png``: the mean return of each round with its 95% band ``+-1.96 sqrt(s_k^2 / n_k)`` (when
  the per-round return variances are recorded), and the overall mean with its batch-means 95% band (named apart
  from the control command's own ``learning_curve.png`` in the same folder);
* ``coverage.png``: the visit counts of each state-action pair on a log scale, valid pairs never tried marked
  white with a red cross, pairs outside the valid mask grey;
* ``episode_lengths.png``: the histogram of episode lengths (when they are recorded), the step limit drawn;
* ``return_variance.png``: the return variance of the most visited pairs at each snapshot of the per-pair moments
  (when they are recorded).

Figures are drawn on :class:`matplotlib.figure.Figure` objects (Agg canvas), as in :mod:`mcrl.plots._results`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mcrl._core.stats import DEFAULT_CONFIDENCE_LEVEL, normal_quantile
from mcrl.diagnostics._convergence import ConvergenceReport, most_visited_pairs, round_sizes, variance_from_moments
from mcrl.plots._figures import new_figure, output_folder, plain_text, save_figure
from mcrl.plots._results import DISAGREE_COLOR, MISSING_COLOR

CURVE_COLOR = "#2171b5"
MEAN_COLOR = "#d94801"
NEVER_COLOR = "white"
VARIANCE_PAIRS = 6
"""Pairs drawn in ``return_variance.png``: the most visited at the end of the run."""
MAX_HEATMAP_STATES = 2000
"""Coverage heatmaps with more states than this show the states in blocks (the fewest visits of each block)."""


def plot_curve_with_bands(ax, curve_episodes, curve_return, report: ConvergenceReport, return_variance=None) -> None:
    """The learning curve, its per-round 95% band (if ``return_variance`` is given) and the mean's batch-means band.

    Args:
        curve_episodes: int ``[K]``, cumulative episodes per round; curve_return: float ``[K]``, mean returns.
        report: gives the overall mean and its standard error.
        return_variance: float ``[K]``, the variance of the returns within each round, or None.
    """
    episodes = np.asarray(curve_episodes, dtype=np.float64)
    returns = np.asarray(curve_return, dtype=np.float64)
    ax.plot(episodes, returns, marker="o" if len(episodes) <= 50 else None, markersize=3.5, linewidth=1.5,
            color=CURVE_COLOR, label="mean return per round")
    if return_variance is not None:
        z = normal_quantile(DEFAULT_CONFIDENCE_LEVEL)
        half = z * np.sqrt(np.asarray(return_variance, dtype=np.float64) / round_sizes(curve_episodes))
        ax.fill_between(episodes, returns - half, returns + half, color=CURVE_COLOR, alpha=0.2, linewidth=0,
                        label="95% band of each round", gid="round-band")
    if np.isfinite(report.mean_return):
        ax.axhline(report.mean_return, color=MEAN_COLOR, linewidth=1.2, label=f"mean {report.mean_return:.4g}")
    if np.isfinite(report.mean_return_se):
        low, high = report.confidence_interval()
        kind = "batch-means band" if report.n_rounds >= 2 else "interval of the one round's episodes"
        ax.axhspan(low, high, color=MEAN_COLOR, alpha=0.15, linewidth=0, gid="batch-means-band",
                   label=f"95% {kind} (SE {report.mean_return_se:.3g})")
    ax.set_xlabel("episodes")
    ax.set_ylabel("mean return")
    ax.grid(alpha=0.3)
    ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4))
    ax.legend(fontsize=8, loc="best")
    z = "n/a" if report.geweke_z is None else f"{report.geweke_z:.2f}"
    rounds = f"{report.n_rounds} round{'' if report.n_rounds == 1 else 's'}"
    ax.set_title(f"learning curve ({rounds}, Geweke z after burn-in = {z})", fontsize=10)


def coverage_grid(visits, valid_pairs=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(log10 visits, never-tried mask, valid mask)``, each ``[n_actions, n_states]`` (actions as rows).

    ``log10`` is NaN for pairs outside the valid mask and for never-tried pairs (drawn separately). A
    ``[n_states]`` table is one row. Tables with more than ``MAX_HEATMAP_STATES`` states are shown in blocks of
    consecutive states, each block's cell holding its fewest visits among valid pairs.
    """
    visits = np.asarray(visits, dtype=np.float64)
    table = visits[:, None] if visits.ndim == 1 else visits
    if valid_pairs is None:
        from mcrl.diagnostics._convergence import default_valid_pairs

        valid = default_valid_pairs(visits)
    else:
        valid = np.asarray(valid_pairs, dtype=bool)
    valid = valid[:, None] if valid.ndim == 1 else valid
    n_states = table.shape[0]
    if n_states > MAX_HEATMAP_STATES:
        block = -(-n_states // MAX_HEATMAP_STATES)
        padded = -(-n_states // block) * block
        shown = np.where(valid, table, np.inf)
        shown = np.pad(shown, ((0, padded - n_states), (0, 0)), constant_values=np.inf)
        shown = shown.reshape(-1, block, table.shape[1]).min(axis=1)
        valid = np.isfinite(shown)
        table = np.where(valid, shown, 0.0)
    never = valid & (table == 0)
    with np.errstate(divide="ignore"):
        logged = np.where(valid & (table > 0), np.log10(np.where(table > 0, table, 1.0)), np.nan)
    return logged.T, never.T, valid.T


def coverage_figure(visits, valid_pairs=None, title: str = "coverage"):
    """A heatmap of ``log10`` visits over actions x states; never-tried valid pairs white with a red cross."""
    import matplotlib

    logged, never, valid = coverage_grid(visits, valid_pairs)
    n_actions, n_states = logged.shape
    fig = new_figure(float(np.clip(0.3 * n_states + 2.5, 6.0, 12.0)), float(np.clip(0.35 * n_actions + 2.2, 2.8, 8.0)))
    ax = fig.add_subplot(1, 1, 1)
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad=MISSING_COLOR, under=NEVER_COLOR)
    finite = logged[np.isfinite(logged)]
    vmax = float(finite.max()) if finite.size else 1.0
    shown = np.where(never, -1.0, logged)
    image = ax.imshow(np.ma.masked_invalid(shown), cmap=cmap, vmin=0.0, vmax=max(vmax, 1.0), aspect="auto",
                      interpolation="nearest", origin="lower")
    a, s = np.nonzero(never)
    ax.scatter(s, a, marker="x", s=30 if n_states <= 100 else 8, color=DISAGREE_COLOR, linewidths=1.2,
               gid="never-tried", label=f"never tried ({len(s)})")
    colorbar = fig.colorbar(image, ax=ax, fraction=0.046, pad=0.03)
    colorbar.set_label("log10 visits", fontsize=8)
    ax.set_xlabel("state")
    ax.set_ylabel("action")
    ax.set_yticks(np.arange(n_actions))
    if len(s):
        ax.legend(fontsize=8, loc="upper right")
    ax.set_title(f"{title}: {int(valid.sum())} valid pairs (grey: not valid)", fontsize=10)
    return fig


def length_histogram_figure(histogram, max_steps: int | None = None):
    """Bars of ``histogram[L]`` episodes of length ``L`` (log-scaled counts), the step limit dashed when it is
    near the lengths (a limit far beyond the longest episode, Blackjack's 100,000 for 1-6 steps, is named in the
    title instead: drawn, it would squeeze the bars into one pixel)."""
    histogram = np.asarray(histogram, dtype=np.float64)
    fig = new_figure(7.0, 3.6)
    ax = fig.add_subplot(1, 1, 1)
    lengths = np.flatnonzero(histogram)
    ax.bar(lengths, histogram[lengths], width=1.0, color=CURVE_COLOR, linewidth=0)
    longest = int(lengths.max()) if lengths.size else 0
    limit_far = max_steps is not None and max_steps > 2 * max(longest, 1)
    if max_steps is not None and not limit_far:
        ax.axvline(max_steps, color=DISAGREE_COLOR, linestyle="--", linewidth=1.2, label=f"step limit {max_steps}")
        ax.legend(fontsize=8)
    ax.set_yscale("log")
    ax.set_xlabel("episode length (steps)")
    ax.set_ylabel("episodes")
    ax.grid(alpha=0.3)
    beyond = f"; step limit {max_steps:,}, beyond the longest {longest:,}" if limit_far else ""
    ax.set_title(f"episode lengths ({int(histogram.sum()):,} episodes{beyond})", fontsize=10)
    return fig


def return_variance_figure(moments, episodes, *, weighted: bool = False, n_pairs: int = VARIANCE_PAIRS,
                           observation=None):
    """Lines of the return variance (:func:`~mcrl.diagnostics._convergence.variance_from_moments`) of the ``n_pairs``
    most visited pairs (the largest count at the last snapshot; off-policy, the largest sum of weights) against the
    episodes played, one point per snapshot.

    Args:
        moments: float ``[C, n_obs, n_actions, 3]``; episodes: int ``[C]``.
        observation: ``flat index -> observation`` (e.g. ``StateSpace.observation``) for the legend; None labels
            states by their flat index.
    """
    moments = np.asarray(moments, dtype=np.float64)
    variance = variance_from_moments(moments, weighted)
    fig = new_figure(7.2, 4.0)
    ax = fig.add_subplot(1, 1, 1)
    for s, a in most_visited_pairs(moments[-1, ..., 0], n_pairs):
        ax.plot(episodes, variance[:, s, a], marker="o" if len(episodes) <= 30 else None, markersize=3,
                linewidth=1.3, label=f"state {s if observation is None else observation(int(s))}, action {a}",
                gid="pair-variance")
    ax.set_xlabel("episodes")
    ax.set_ylabel("weighted return variance" if weighted else "return variance")
    ax.grid(alpha=0.3)
    ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4))
    if ax.lines:
        ax.legend(fontsize=8, loc="best")
    ax.set_title(f"return variance of the {len(ax.lines)} most visited pairs ({len(episodes)} snapshots)",
                 fontsize=10)
    return fig


def write_diagnostic_figures(out_dir, report: ConvergenceReport, *, curve_episodes=None, curve_return=None,
                             return_variance=None, visits=None, valid_pairs=None, length_histogram=None,
                             pair_return_moments=None, checkpoint_episodes=None, weighted: bool = False,
                             title: str = "", observation=None) -> list[Path]:
    """Write the figures the records allow (see the module docstring); returns the paths written.
    ``observation``: see :func:`return_variance_figure`."""
    out = output_folder(out_dir)
    paths = []
    if curve_return is not None and len(curve_return):
        fig = new_figure(7.2, 4.0)
        plot_curve_with_bands(fig.add_subplot(1, 1, 1), curve_episodes, curve_return, report, return_variance)
        if title:
            fig.suptitle(plain_text(title), fontsize=11)
        paths.append(save_figure(fig, out / "convergence_curve.png"))
    if visits is not None:
        figure = coverage_figure(visits, valid_pairs, plain_text(title or "coverage"))
        paths.append(save_figure(figure, out / "coverage.png"))
    if length_histogram is not None and np.sum(length_histogram) > 0:
        figure = length_histogram_figure(length_histogram, report.max_steps)
        paths.append(save_figure(figure, out / "episode_lengths.png"))
    if pair_return_moments is not None and len(pair_return_moments):
        fig = return_variance_figure(pair_return_moments, checkpoint_episodes, weighted=weighted,
                                     observation=observation)
        paths.append(save_figure(fig, out / "return_variance.png"))
    return paths
