"""The figures of a critic's audit (:func:`mcrl.prediction._agents.audit_critic`), written by ``mcrl audit --plot``.

* ``critic_calibration.png``: the critic's value deciles against the mean Monte Carlo return in each, with 95%
  intervals, and the diagonal a calibrated critic lies on;
* ``critic_bias_by_step.png``: the bias ``C(S_t) - G_t`` at each of the first time steps with its 95% interval, and
  the pooled bias's band.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mcrl.plots._figures import new_figure, output_folder, plain_text, save_figure

POINT_COLOR = "#2171b5"
BAND_COLOR = "#d94801"


def write_audit_figures(audit, out_dir) -> list[Path]:
    """Write the audit's two figures into ``out_dir`` (made if needed); their paths."""
    folder = output_folder(out_dir)
    return [save_figure(calibration_figure(audit), folder / "critic_calibration.png"),
            save_figure(bias_by_step_figure(audit), folder / "critic_bias_by_step.png")]


def calibration_figure(audit):
    fig = new_figure(5.5, 4.5)
    ax = fig.add_subplot()
    rows = audit.calibration
    critic = np.array([row["critic_mean"] for row in rows])
    mean = np.array([row["return_mean"] for row in rows])
    low = np.array([row["return_ci"][0] for row in rows])
    high = np.array([row["return_ci"][1] for row in rows])
    level = f"{100 * audit.evaluation.confidence_level:g}%"
    ax.errorbar(critic, mean, yerr=[mean - low, high - mean], fmt="o", color=POINT_COLOR, capsize=3,
                label=f"mean Monte Carlo return, {level} interval\n(the steps of a decile taken as independent)")
    span = [min(critic.min(), low.min()), max(critic.max(), high.max())]
    ax.plot(span, span, color="grey", linestyle="--", linewidth=1, label="calibrated: return = critic")
    ax.set_xlabel(f"critic {'V(s)' if audit.critic_kind == 'v' else 'Q(s, a)'} (decile mean)")
    ax.set_ylabel("mean return G_t")
    ax.set_title(f"{plain_text(Path(audit.critic).name)} against Monte Carlo returns:\n{audit.verdict}", fontsize=9)
    ax.legend(fontsize=8)
    return fig


def bias_by_step_figure(audit):
    fig = new_figure(6.0, 3.8)
    ax = fig.add_subplot()
    steps = np.array([t for t, _ in audit.by_time_step])
    value = np.array([bias.value for _, bias in audit.by_time_step])
    low = np.array([bias.interval[0] for _, bias in audit.by_time_step])
    high = np.array([bias.interval[1] for _, bias in audit.by_time_step])
    ax.fill_between(steps, low, high, color=POINT_COLOR, alpha=0.25, linewidth=0)
    level = f"{100 * audit.evaluation.confidence_level:g}%"
    ax.plot(steps, value, color=POINT_COLOR, label=f"C(S_t) - G_t at step t, {level} interval")
    pooled_low, pooled_high = audit.bias.interval
    ax.axhspan(pooled_low, pooled_high, color=BAND_COLOR, alpha=0.3, label=f"pooled bias, {level} interval")
    ax.axhline(0.0, color="grey", linewidth=1)
    ax.set_xlabel("time step t")
    ax.set_ylabel("bias")
    ax.legend(fontsize=8)
    return fig
