"""The learning curve of a multi-seed control run with its band across seeds (``mcrl control --seeds K --plot``)."""

from __future__ import annotations


def write_curve_band(curve: dict, n_seeds: int, directory, confidence_level: float, title: str):
    """``learning_curve_seeds.png``: the mean return per round across seeds and its band; for the adaptive learner
    a second panel with the fraction of optimal actions (its band within [0, 1]).

    ``curve`` is :func:`mcrl.runs._multiseed.curve_record` of the run: ``episodes``, ``mean``, ``low``, ``high`` and
    optionally ``optimal_action_fraction`` (``mean``, ``low``, ``high``)."""
    from mcrl.plots._figures import new_figure, output_folder, plain_text, save_figure

    directory = output_folder(directory)
    fraction = curve.get("optimal_action_fraction")
    panels = 1 if fraction is None else 2
    figure = new_figure(6 * panels, 4)
    axes = figure.subplots(1, panels, squeeze=False)
    left = axes[0, 0]
    left.plot(curve["episodes"], curve["mean"], label=f"mean of {n_seeds} seeds")
    left.fill_between(curve["episodes"], curve["low"], curve["high"], alpha=0.3,
                      label=f"{100 * confidence_level:g}% interval")
    left.set_xlabel("episodes")
    left.set_ylabel("mean return of the round")
    left.set_title(plain_text(title))
    left.legend()
    if fraction is not None:
        right = axes[0, 1]
        right.plot(curve["episodes"], fraction["mean"], label=f"mean of {n_seeds} seeds")
        right.fill_between(curve["episodes"], fraction["low"], fraction["high"], alpha=0.3,
                           label=f"{100 * confidence_level:g}% interval, within [0, 1]")
        right.set_ylim(0.0, 1.02)
        right.set_xlabel("episodes")
        right.set_ylabel("fraction of optimal actions")
        right.legend()
    return save_figure(figure, directory / "learning_curve_seeds.png")
