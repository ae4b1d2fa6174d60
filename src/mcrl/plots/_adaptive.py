"""The figure of the adaptive learner on a drifting environment: the fraction of optimal actions against the
episodes played (docs/nonstationary.md).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mcrl.control._adaptive import AdaptiveControlResult, learner_label
from mcrl.envs._base import Environment
from mcrl.envs._drifting import phase_models


def plot_optimal_action_fraction(results: dict[str, AdaptiveControlResult], path, *, switch_at: int | None = None,
                                 title: str | None = None) -> Path:
    """A PNG of each learner's fraction of optimal actions against episodes (and the switch as a dashed line).

    Args:
        results: label -> result (e.g. from :func:`drift_experiment`).
        path: the PNG file to write (its folder is created).
        switch_at: the episode the optimal action changes, drawn as a vertical line, or None.
        title: the figure title.
    """
    from mcrl.plots._figures import new_figure, output_folder, plain_text, save_figure

    path = output_folder(Path(path).parent) / Path(path).name
    fig = new_figure(7.2, 4.2)
    ax = fig.add_subplot(1, 1, 1)
    for label, result in results.items():
        ax.plot(result.curve_episodes, result.curve_optimal_fraction, linewidth=1.4, label=label)
    if switch_at is not None:
        ax.axvline(switch_at, color="black", linestyle="--", linewidth=1.0, label=f"switch (episode {switch_at:,})")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("episodes")
    ax.set_ylabel("fraction of optimal actions per curve point")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="center right")
    ax.set_title(plain_text(title or "Fraction of optimal actions"), fontsize=10)
    return save_figure(fig, path)


def write_adaptive_figures(env: Environment, result: AdaptiveControlResult, out_dir) -> list[Path]:
    """``optimal_action_fraction.png`` of one run in ``out_dir`` (nothing if the env has no model)."""
    if not np.isfinite(result.curve_optimal_fraction).any():
        return []
    phases = phase_models(env)
    switch = phases[1][1] if phases is not None else None
    title = f"{env.id}: adaptive on-policy MC control, {result.n_episodes:,} episodes"
    return [plot_optimal_action_fraction({learner_label(result): result}, Path(out_dir) / "optimal_action_fraction.png",
                                         switch_at=switch, title=title)]
