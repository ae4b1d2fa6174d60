"""The report of ``mcrl evaluate --report DIR``: PNG figures and a static ``index.html`` showing them with the numbers.

The folder holds

* ``weights.png``: the distribution of ``log10 w_e``, the episode weights ``w_e = prod_t rho_t`` (after clipping and
  truncation, if any; episodes of weight 0 as a hatched bar of their own), beside the share of the total weight held
  by the ``k`` heaviest episodes (the curve behind the Kish ESS and the "one episode holds more than half" warning);
* ``ess_over_time.png``: the Kish ESS of the per-decision weights ``rho_{0:t}`` at each step ``t``, beside the number
  of episodes still running there (an upper bound of ``ESS_t``) and the warning threshold;
* ``estimates.png``: each estimate with its confidence interval; ``comparison.png`` with ``--compare``: both
  targets' values and the paired interval of their difference;
* ``index.html``: the figures (relative links) with the estimates, the comparison, the diagnostics, the warnings,
  the skipped episodes and their quarantine file, and the command and settings. It is one static page: inline CSS,
  no script, nothing fetched from the network.

Everything is drawn from the evaluation document of ``mcrl evaluate --json`` (plain JSON data, non-finite numbers as
None; schema in docs/ope-cli.md) and the episode log weights. matplotlib is imported inside the functions and draws
on :class:`matplotlib.figure.Figure` objects, so pyplot's global state is never touched.
"""

from __future__ import annotations

import html
import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mcrl._core.errors import McrlInputError
from mcrl._core.version import __version__
from mcrl.plots._figures import new_figure, plain_text, save_figure

INDEX = "index.html"
FIGURE_FILES = {
    "weights": "weights.png",
    "ess": "ess_over_time.png",
    "estimates": "estimates.png",
    "comparison": "comparison.png",
}
ESTIMATOR_NAMES = {
    "ois": "ordinary importance sampling",
    "wis": "weighted importance sampling",
    "pdis": "per-decision importance sampling",
    "wpdis": "weighted per-decision importance sampling",
    "dr": "doubly robust",
    "wdr": "weighted doubly robust",
    "on-policy": "on-policy Monte Carlo",
}
WEIGHT_COLOR = "#2171b5"
RUNNING_COLOR = "#969696"
THRESHOLD_COLOR = "#cb181d"
DIFFERENCE_COLOR = "#6a51a3"
MAX_SKIPPED_ROWS = 50
"""Skipped episodes the page lists; the quarantine file holds all of them."""


# ----------------------------------------------------------------------------------------------------------------
# Numbers behind the figures


def log10_weights(log_w: np.ndarray) -> tuple[np.ndarray, int]:
    """``(log10 w_e of the positive weights, number of zero weights)`` from natural-log weights ``log_w`` [n]."""
    log_w = np.asarray(log_w, dtype=np.float64)
    positive = log_w > -np.inf
    return log_w[positive] / math.log(10.0), int(np.count_nonzero(~positive))


def top_weight_share(log_w: np.ndarray) -> np.ndarray:
    """float64 ``[n_positive]``: entry ``k - 1`` is the share of ``sum_e w_e`` held by the ``k`` largest weights.

    Computed from ``log w_e`` shifted by its maximum, so weights like ``2^10000`` are fine. Empty if every weight
    is 0. The last entry is 1; the first is the ``max_weight`` diagnostic.
    """
    log_w = np.asarray(log_w, dtype=np.float64)
    log_w = np.sort(log_w[log_w > -np.inf])[::-1]
    if log_w.size == 0:
        return log_w
    w = np.exp(log_w - log_w[0])
    cumulative = np.cumsum(w)
    return cumulative / cumulative[-1]


# ----------------------------------------------------------------------------------------------------------------
# Figures


def weights_figure(log_w: np.ndarray, diagnostics: dict[str, Any], title: str):
    """Histogram of ``log10 w_e`` (weight-0 episodes as a hatched bar) beside the share held by the heaviest ``k``."""
    fig = new_figure(10.0, 3.9)
    hist_ax, share_ax = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.25, 1.0]})
    log10_w, n_zero = log10_weights(log_w)
    n = len(log_w)
    if log10_w.size:
        bins = _weight_bins(log10_w)
        hist_ax.hist(log10_w, bins=bins, color=WEIGHT_COLOR, alpha=0.85, edgecolor="white", linewidth=0.5,
                     label="episodes of weight w > 0")
        hist_ax.axvline(0.0, color="black", linestyle="--", linewidth=1.0, label="w = 1")
    if n_zero:
        width = float(np.min(np.diff(bins))) if log10_w.size else 1.0
        left = min(float(bins[0]), 0.0) if log10_w.size else 0.0
        x_zero = left - 2.0 * width
        hist_ax.bar([x_zero], [n_zero], width=width, color="#d9d9d9", edgecolor="#737373", hatch="//",
                    label=f"weight 0 ({100 * n_zero / n:.3g}%)")
        x_max = hist_ax.get_xlim()[1]
        hist_ax.set_xticks([x for x in hist_ax.get_xticks() if left - 1e-9 <= x <= x_max])
        hist_ax.set_xlim(x_zero - width, x_max)
        hist_ax.text(x_zero, n_zero, "w = 0", ha="center", va="bottom", fontsize=8)
        hist_ax.set_ylim(0.0, hist_ax.get_ylim()[1] * 1.08)
    if not log10_w.size and not n_zero:
        hist_ax.text(0.5, 0.5, "no episodes", ha="center", va="center", transform=hist_ax.transAxes)
    hist_ax.legend(fontsize=8, loc="best", frameon=False)
    limits = [f"ratios clipped at {diagnostics['clip']:g}" if diagnostics.get("clip") is not None else "",
              f"weights capped at {diagnostics['truncate']:g}" if diagnostics.get("truncate") is not None else ""]
    limits_text = "".join(f", {text}" for text in limits if text)
    hist_ax.set_title(f"Episode weights ({n:,} episodes{limits_text})", fontsize=10)
    hist_ax.set_xlabel("log10 w,   w = \u220f\u209c \u03c0(A\u209c|S\u209c) / b(A\u209c|S\u209c)")
    hist_ax.set_ylabel("episodes")
    hist_ax.grid(alpha=0.3)

    share = top_weight_share(log_w)
    if share.size:
        k = np.arange(1, share.size + 1)
        share_ax.step(k, share, where="post", color=WEIGHT_COLOR, linewidth=1.6)
        share_ax.set_xscale("log")
        share_ax.set_xlim(0.8, max(share.size, 2) * 1.25)
        threshold = _threshold(diagnostics, "max_weight_share")
        if threshold is not None:
            share_ax.axhline(threshold, color=THRESHOLD_COLOR, linestyle=":", linewidth=1.2,
                             label=f"warning if one episode holds > {100 * threshold:g}%")
        dominant = threshold is not None and share[0] > threshold
        share_ax.plot([1], [share[0]], "o", color=THRESHOLD_COLOR if dominant else WEIGHT_COLOR, markersize=5,
                      label=f"heaviest episode: {100 * share[0]:.3g}%")
        share_ax.legend(fontsize=8, loc="upper left", frameon=False)
    else:
        share_ax.text(0.5, 0.5, "no positive weight", ha="center", va="center", transform=share_ax.transAxes)
    share_ax.set_ylim(0.0, 1.03)
    share_ax.set_xlabel("k heaviest episodes")
    share_ax.set_ylabel("share of the total weight")
    ess = diagnostics.get("ess")
    ess_text = "" if ess is None else f": ESS {ess:,.1f} ({100 * diagnostics['ess_fraction']:.3g}%)"
    share_ax.set_title(f"Concentration{ess_text}", fontsize=10)
    share_ax.grid(alpha=0.3, which="both")
    fig.suptitle(title, fontsize=11)
    return fig


def ess_figure(diagnostics: dict[str, Any], title: str):
    """``ESS_t`` of the per-decision weights and the episodes still running, against the step ``t`` (log scale)."""
    from matplotlib.ticker import MaxNLocator

    fig = new_figure(8.0, 3.9)
    ax = fig.add_subplot(1, 1, 1)
    ess_t = _float_array(diagnostics.get("ess_t", []))
    running_t = _float_array(diagnostics.get("n_running_t", []))
    t = np.arange(ess_t.size)
    marker = "o" if ess_t.size <= 30 else None
    ax.plot(t, running_t, color=RUNNING_COLOR, linewidth=1.4, marker=marker, markersize=3.5,
            label="episodes still running at t")
    zero = ess_t == 0.0  # off a log axis: drawn as marks at its foot, the line broken there
    ax.plot(t, np.where(zero, np.nan, ess_t), color=WEIGHT_COLOR, linewidth=1.8, marker=marker, markersize=4,
            label="Kish ESS of $\\rho_{0:t}$ over them")
    fraction = _threshold(diagnostics, "ess_t_fraction_min")
    n = diagnostics.get("n_episodes")
    if fraction is not None and n:
        ax.axhline(fraction * n, color=THRESHOLD_COLOR, linestyle=":", linewidth=1.2,
                   label=f"{100 * fraction:g}% of the episodes")
    collapse = diagnostics.get("ess_t_collapse_step")
    if collapse is not None:
        ax.axvline(collapse, color=THRESHOLD_COLOR, linewidth=1.0, alpha=0.6, label=f"collapse at t = {collapse}")
    positive = np.concatenate([ess_t[ess_t > 0], running_t[running_t > 0]])
    if positive.size:
        ax.set_yscale("log")
        bottom = max(positive.min() / 2.0, 0.5)
        ax.set_ylim(bottom, positive.max() * 2.0)
        if zero.any():
            ax.plot(t[zero], np.full(int(zero.sum()), bottom * 1.25), "v", color=WEIGHT_COLOR, markersize=6,
                    linestyle="none", gid="ess-zero", label="ESS 0: every running episode's weight is 0")
    if t.size <= 1:
        ax.set_xlim(-0.5, 0.5)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("time step t")
    ax.set_ylabel("episodes")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="best", frameon=False)
    ax.set_title(title, fontsize=11)
    return fig


def estimates_figure(estimates: dict[str, dict[str, Any]], title: str):
    """Each estimate with its confidence interval, one row per estimator (a one-sided bound drawn as an arrow)."""
    names = list(estimates)
    fig = new_figure(7.5, 1.0 + 0.42 * max(len(names), 1))
    ax = fig.add_subplot(1, 1, 1)
    rows = [(name, estimates[name]) for name in names]
    _interval_rows(ax, [(name, e.get("value"), *_interval(e)) for name, e in rows],
                   [f"C{i}" for i in range(len(rows))])
    ax.set_xlabel("expected return of the target")
    levels = {e.get("confidence_level") for _, e in rows} - {None}
    methods = {e.get("ci_method") for _, e in rows} - {None}
    detail = ", ".join(filter(None, [_level_text(levels), ", ".join(sorted(methods))]))
    ax.set_title(f"{title}\n{detail} intervals" if detail else title, fontsize=10)
    return fig


def comparison_figure(comparison: dict[str, Any], title: str):
    """Both targets' values with their intervals, beside the difference ``a - b`` and its paired interval."""
    fig = new_figure(10.0, 2.6)
    values_ax, difference_ax = fig.subplots(1, 2)
    rows = [(plain_text(comparison[side].get("target", side)), comparison[side].get("value"),
             *_interval(comparison[side]))
            for side in ("a", "b")]
    _interval_rows(values_ax, rows, ["C0", "C1"])
    values_ax.set_xlabel("expected return")
    values_ax.set_title(f"values by {comparison.get('estimator', '')}", fontsize=10)
    _interval_rows(difference_ax, [("difference", comparison.get("difference"), *_interval(comparison))],
                   [DIFFERENCE_COLOR], include=(0.0,))  # the zero line the decision is made against, always in view
    difference_ax.axvline(0.0, color="black", linewidth=1.0)
    difference_ax.set_xlabel(f"{rows[0][0]} \u2212 {rows[1][0]}")
    level = _level_text({comparison.get("confidence_level")} - {None})
    difference_ax.set_title(f"paired {level} interval of the difference", fontsize=10)
    fig.suptitle(title, fontsize=11)
    return fig


def _interval_rows(ax, rows: Sequence[tuple[str, float | None, float | None, float | None]],
                   colors: Sequence[str], include: Sequence[float] = ()) -> None:
    """Rows ``(label, value, low, high)`` top to bottom: a point and its interval, the numbers on the right; the
    x-axis spans them and the values ``include`` (a reference line drawn afterwards).

    A missing end (a one-sided bound) is drawn as an arrow running to the edge of the axes.
    """
    span = [x for _, value, low, high in rows for x in (value, low, high) if x is not None] + list(include) or [0.0]
    x_min, x_max = min(span), max(span)
    pad = 0.08 * (x_max - x_min) if x_max > x_min else max(abs(x_min) * 0.1, 0.1)
    left, right = x_min - pad, x_max + pad
    y_of = {i: len(rows) - 1 - i for i in range(len(rows))}
    for i, ((_, value, low, high), color) in enumerate(zip(rows, colors, strict=True)):
        y = y_of[i]
        if low is not None or high is not None:
            lo = left + 0.15 * pad if low is None else low
            hi = right - 0.15 * pad if high is None else high
            ax.plot([lo, hi], [y, y], color=color, linewidth=2.2, solid_capstyle="butt")
            for end, bounded, arrow in ((lo, low is not None, "<"), (hi, high is not None, ">")):
                ax.plot([end], [y], marker="|" if bounded else arrow, color=color,
                        markersize=11 if bounded else 7, markeredgewidth=2.0)
        if value is not None:
            ax.plot([value], [y], "o", color="white", markeredgecolor=color, markeredgewidth=2.0, markersize=7,
                    zorder=3)
    ticks = [y_of[i] for i in range(len(rows))]
    ax.set_yticks(ticks, [label for label, *_ in rows])
    numbers = ax.twinx()
    numbers.set_yticks(ticks, [f"{_number(value)}  [{_number(low)}, {_number(high)}]"
                               for _, value, low, high in rows], fontsize=8, family="monospace")
    numbers.tick_params(axis="y", length=0)
    for axes in (ax, numbers):
        axes.set_ylim(-0.7, len(rows) - 0.3)
    ax.set_xlim(left, right)
    ax.grid(axis="x", alpha=0.3)


def _interval(entry: dict[str, Any]) -> tuple[float | None, float | None]:
    ci = entry.get("ci") or [None, None]
    return ci[0], ci[1]


def _level_text(levels: set) -> str:
    return ", ".join(f"{100 * level:g}%" for level in sorted(levels))


def _weight_bins(log10_w: np.ndarray) -> np.ndarray | int:
    """Histogram bins: one per distinct value when the weights take few values (deterministic targets), else auto."""
    distinct = np.unique(np.round(log10_w, 9))
    if distinct.size <= 40:
        step = np.min(np.diff(distinct)) if distinct.size > 1 else 1.0
        width = min(step * 0.8, 1.0)
        return np.sort(np.concatenate([distinct - width / 2, distinct + width / 2]))
    return np.histogram_bin_edges(log10_w, bins="auto")[:201]


def _threshold(diagnostics: dict[str, Any], name: str) -> float | None:
    return (diagnostics.get("thresholds") or {}).get(name)


def _float_array(values) -> np.ndarray:
    return np.array([math.nan if v is None else v for v in values], dtype=np.float64)


# ----------------------------------------------------------------------------------------------------------------
# The page


CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, "DejaVu Sans", sans-serif; color: #1f2328;
       margin: 0; background: #f6f8fa; line-height: 1.45; }
main { max-width: 1120px; margin: 0 auto; padding: 24px 32px 48px; background: white; }
h1 { font-size: 1.55em; margin: 0 0 4px; }
h2 { font-size: 1.2em; margin: 32px 0 8px; padding-bottom: 4px; border-bottom: 1px solid #d0d7de; }
h3 { font-size: 1.0em; margin: 18px 0 6px; color: #424a53; }
.subtitle { color: #59636e; margin: 0 0 16px; }
.cards { display: flex; flex-wrap: wrap; gap: 12px; margin: 16px 0; }
.card { border: 1px solid #d0d7de; border-radius: 6px; padding: 8px 14px; min-width: 120px; }
.card .label { font-size: 0.8em; color: #59636e; }
.card .number { font-size: 1.25em; font-variant-numeric: tabular-nums; }
.card.alert { border-color: #d4a72c; background: #fff8c5; }
table { border-collapse: collapse; margin: 6px 0 12px; font-size: 0.92em; }
th, td { border: 1px solid #d0d7de; padding: 4px 9px; text-align: left; vertical-align: top; }
th { background: #f6f8fa; }
td.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
td.note { font-size: 0.85em; color: #424a53; max-width: 420px; }
tr:nth-child(even) td { background: #fbfcfd; }
table.inner { margin: 0; font-size: 0.85em; }
code.key { font-size: 0.78em; color: #59636e; }
.warnings { border: 1px solid #d4a72c; background: #fff8c5; border-radius: 6px; padding: 8px 16px; }
.warnings li { margin: 4px 0; }
.ok { border: 1px solid #4ac26b; background: #dafbe1; border-radius: 6px; padding: 8px 16px; }
code, pre { font-family: ui-monospace, SFMono-Regular, Menlo, Consolas, "DejaVu Sans Mono", monospace;
            font-size: 0.88em; }
pre { background: #f6f8fa; border: 1px solid #d0d7de; border-radius: 6px; padding: 10px; white-space: pre-wrap;
      word-break: break-all; }
figure { margin: 12px 0; }
figure img { max-width: 100%; border: 1px solid #d0d7de; border-radius: 4px; }
figcaption { font-size: 0.85em; color: #59636e; }
ul.assumptions { margin: 0; padding-left: 16px; font-size: 0.85em; color: #424a53; }
ul.assumptions li.run-note { font-style: italic; color: #59636e; }
ul.assumptions.shared { font-size: 0.92em; margin-bottom: 12px; }
"""

DIAGNOSTIC_GROUPS: tuple[tuple[str, tuple[tuple[str, str], ...]], ...] = (
    ("Episode weights", (
        ("ess", "Kish effective sample size (sum w)\u00b2 / sum w\u00b2"),
        ("ess_fraction", "ESS / number of episodes"),
        ("max_weight", "share of the total weight held by the heaviest episode"),
        ("log_max_weight", "largest log w"),
        ("weight_quantiles", "quantiles of w / mean(w)"),
        ("zero_weight_episodes", "episodes of weight 0 (a logged action the target never takes)"),
        ("zero_weight_share", "share of the episodes of weight 0"),
        ("clip", "per-step ratio clipped at"),
        ("clipped_steps", "steps whose ratio was clipped"),
        ("truncate", "cumulative weight capped at"),
        ("capped_episodes", "episodes whose weight was capped"),
        ("max_log_step_ratio", "largest per-step log ratio (before clipping)"),
    )),
    ("Per-decision weights over time", (
        ("ess_t_collapse_step", "first relevant step where ESS_t falls below the threshold"),
    )),
    ("Episode lengths", (
        ("length_min", "shortest episode"),
        ("length_mean", "mean length"),
        ("length_quantiles", "length quantiles"),
        ("length_max", "longest episode"),
        ("n_terminated", "episodes that reached a terminal state"),
        ("n_truncated", "episodes cut off (truncated)"),
    )),
    ("Support of the target", (
        ("support_checked", "checked (needs a target policy table or a target function)"),
        ("support_check", "which check: per state (\"states\") or per action (\"actions\")"),
        ("support_unlogged_actions", "actions never logged anywhere"),
        ("support_violation_states", "visited states where the target uses actions never logged there"),
        ("support_violation_states_certain", "... of which certainly outside the behaviour's support"),
        ("support_violation_states_uncertain", "... the others (their unlogged actions may just not be drawn yet)"),
        ("support_violation_mass", "target mass on unlogged actions per logged step"),
        ("support_violation_step_share", "share of logged steps with more than 0.001 on unlogged actions"),
        ("support_violation_examples", "examples"),
    )),
    ("Logged behaviour probabilities", (
        ("n_logged_pairs", "state-action pairs logged"),
        ("min_behavior_prob", "smallest behaviour probability"),
        ("small_behavior_prob_steps", "steps with a small behaviour probability"),
        ("small_behavior_prob_steps_target_positive", "... of which the target takes the action"),
        ("min_behavior_prob_target_positive", "smallest behaviour probability of an action the target takes"),
        ("varying_behavior_prob_checked", "checked (needs table states, not feature vectors)"),
        ("varying_behavior_prob_pairs", "pairs logged with different probabilities"),
        ("max_behavior_prob_spread", "largest spread of one pair's probabilities"),
        ("varying_behavior_prob_examples", "examples"),
        ("inconsistent_prob_sum_states", "states whose probabilities no single policy could give"),
        ("max_prob_sum_error", "largest error of a state's probability sum"),
        ("inconsistent_prob_sum_examples", "examples"),
    )),
)
"""The diagnostics the page lists, grouped, with what each means; other scalar entries go in a last group."""

SKIPPED_KEYS = ("thresholds", "warnings")
"""Diagnostics the page shows elsewhere; per-step arrays (keys ending in ``_t``) are drawn, not listed."""


def index_html(document: dict[str, Any], figures: dict[str, str], *, command: str | None = None,
               quarantine_href: str | None = None) -> str:
    """The report page of an evaluation ``document`` (plain JSON data, see docs/ope-cli.md).

    ``figures`` maps a figure key of :data:`FIGURE_FILES` to its link relative to the page; ``quarantine_href`` is
    the relative link of the quarantine file, if there is one.
    """
    target = document.get("target", "target")
    logs = document.get("logs", "")
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>mcrl evaluate: {_e(target)}</title>",
        f"<style>{CSS}</style></head><body><main>",
        f"<h1>Off-policy evaluation of <code>{_e(target)}</code></h1>",
        f'<p class="subtitle">logs <code>{_e(logs)}</code>{_behaviour_text(document)}</p>',
        _cards(document),
        _warnings_section(document.get("warnings") or []),
        _estimates_section(document.get("estimates") or {}, figures),
    ]
    if document.get("comparison"):
        parts.append(_comparison_section(document["comparison"], figures))
    parts += [
        _diagnostics_section(document.get("diagnostics") or {}, figures),
        _skipped_section(document.get("skipped") or {}, quarantine_href),
        _settings_section(document, command),
        "</main></body></html>",
    ]
    return "\n".join(parts) + "\n"


def _behaviour_text(document: dict[str, Any]) -> str:
    ids = document.get("behavior_policy_ids")
    env = document.get("env")
    text = f", environment <code>{_e(env)}</code>" if env else ""
    if ids:
        text += ", behaviour policies " + ", ".join(f"<code>{_e(i)}</code>" for i in ids)
    return text


def _cards(document: dict[str, Any]) -> str:
    diagnostics = document.get("diagnostics") or {}
    skipped = (document.get("skipped") or {}).get("n_episodes", 0)
    n_warnings = len(document.get("warnings") or [])
    ess = diagnostics.get("ess")
    ess_text = "-" if ess is None else f"{ess:,.1f} ({100 * diagnostics.get('ess_fraction', 0.0):.3g}%)"
    seconds = document.get("seconds")
    cards = [
        ("episodes", f"{document.get('n_episodes', 0):,}", False),
        ("steps", f"{document.get('n_steps', 0):,}", False),
        ("effective sample size", ess_text, any(w.get("code", "").startswith("low_ess")
                                                for w in document.get("warnings") or [])),
        ("warnings", str(n_warnings), n_warnings > 0),
        ("episodes skipped", f"{skipped:,}", skipped > 0),
        ("seconds", "-" if seconds is None else f"{seconds:.2f}", False),
    ]
    items = "".join(f'<div class="card{" alert" if alert else ""}"><div class="label">{_e(label)}</div>'
                    f'<div class="number">{_e(value)}</div></div>' for label, value, alert in cards)
    return f'<div class="cards">{items}</div>'


def _warnings_section(warnings: list[dict[str, Any]]) -> str:
    if not warnings:
        return ('<h2 id="warnings">Warnings</h2><p class="ok">No warning: every diagnostic is within its '
                "threshold.</p>")
    items = []
    for w in warnings:
        detail = ""
        if w.get("value") is not None or w.get("threshold") is not None:
            detail = f" (value {_number(w.get('value'))}, threshold {_number(w.get('threshold'))})"
        items.append(f"<li><code>{_e(w.get('code', ''))}</code> {_e(w.get('message', ''))}{_e(detail)}</li>")
    return f'<h2 id="warnings">Warnings</h2><ul class="warnings">{"".join(items)}</ul>'


def _estimates_section(estimates: dict[str, dict[str, Any]], figures: dict[str, str]) -> str:
    """The estimates table; what every estimate rests on is listed once below it, what one rests on in its row."""
    shared_assumptions = _shared([e.get("assumptions") or [] for e in estimates.values()])
    shared_notes = _shared([e.get("notes") or [] for e in estimates.values()])
    rows = []
    for name, e in estimates.items():
        low, high = _interval(e)
        own = [text for text in e.get("assumptions") or [] if text not in shared_assumptions]
        notes = [text for text in e.get("notes") or [] if text not in shared_notes]
        rows.append([
            f"<td><b>{_e(name)}</b><br><small>{_e(ESTIMATOR_NAMES.get(name, ''))}</small></td>",
            _num(e.get("value")), _num(e.get("standard_error")), _num(low), _num(high), _num(e.get("n_episodes")),
            f'<td class="note">{_assumption_list(own, notes)}</td>',
        ])
    levels = _level_text({e.get("confidence_level") for e in estimates.values()} - {None})
    methods = ", ".join(sorted({str(e.get("ci_method")) for e in estimates.values()} - {"None"}))
    header = ["estimator", "value", "std. error", f"{levels} CI low", f"{levels} CI high", "episodes used",
              "rests also on"]
    shared = ""
    if shared_assumptions or shared_notes:
        shared = ("<p>Every estimate and its interval rest on:</p>"
                  + _assumption_list(shared_assumptions, shared_notes).replace('class="assumptions"',
                                                                               'class="assumptions shared"', 1))
    return (f'<h2 id="estimates">Estimates ({_e(levels)} {_e(methods)} intervals)</h2>' + _table(header, rows) + shared
            + _figure_html(figures.get("estimates"), "each estimate with its confidence interval"))


def _shared(lists: Sequence[Sequence[str]]) -> list[str]:
    """The entries common to every list, in the order of the first (none when there is at most one list)."""
    if len(lists) < 2:
        return []
    return [text for text in lists[0] if all(text in other for other in lists[1:])]


def _assumption_list(assumptions, notes) -> str:
    """The assumptions of an estimate (a list of sentences) and the notes on this run, as a compact list."""
    if isinstance(assumptions, str):
        assumptions = [assumptions]
    items = [f"<li>{_e(text)}</li>" for text in assumptions or []]
    items += [f'<li class="run-note">{_e(text)}</li>' for text in notes or []]
    return f'<ul class="assumptions">{"".join(items)}</ul>' if items else ""


def _comparison_section(comparison: dict[str, Any], figures: dict[str, str]) -> str:
    rows = []
    for side in ("a", "b"):
        entry = comparison.get(side) or {}
        low, high = _interval(entry)
        rows.append([f"<td>{_e(entry.get('target', side))}</td>", _num(entry.get("value")),
                     _num(entry.get("standard_error")), _num(low), _num(high)])
    low, high = _interval(comparison)
    label = f"{comparison['a'].get('target', 'a')} \u2212 {comparison['b'].get('target', 'b')}"
    rows.append([f"<td><b>{_e(label)}</b> (paired)</td>", _num(comparison.get("difference")),
                 _num(comparison.get("standard_error")), _num(low), _num(high)])
    level = _level_text({comparison.get("confidence_level")} - {None})
    return (f'<h2 id="comparison">Comparison by {_e(comparison.get("estimator", ""))}</h2>'
            + _table(["target", "value", "std. error", f"{level} CI low", f"{level} CI high"], rows)
            + _assumption_list(comparison.get("assumptions"), [])
            + _figure_html(figures.get("comparison"), "both values and the paired interval of their difference"))


def _diagnostics_section(diagnostics: dict[str, Any], figures: dict[str, str]) -> str:
    parts = ['<h2 id="diagnostics">Diagnostics</h2>']
    listed = set(SKIPPED_KEYS) | {"n_episodes", "n_steps", "gamma"}
    for title, entries in DIAGNOSTIC_GROUPS:
        rows = [[f"<td>{_e(label)}<br><code class=\"key\">{_e(key)}</code></td>", _value_cell(diagnostics[key])]
                for key, label in entries if key in diagnostics]
        listed.update(key for key, _ in entries)
        if rows:
            parts.append(f"<h3>{_e(title)}</h3>" + _table(["diagnostic", "value"], rows))
        if title == "Episode weights":
            parts.append(_figure_html(figures.get("weights"), "distribution and concentration of the episode "
                                                               "weights"))
        if title.startswith("Per-decision"):
            parts.append(_figure_html(figures.get("ess"), "effective sample size of the per-decision weights "
                                                           "over time"))
    others = [[f"<td><code>{_e(key)}</code></td>", _value_cell(value)]
              for key, value in diagnostics.items() if key not in listed and not _per_step(key, value)]
    if others:
        parts.append("<h3>Other</h3>" + _table(["diagnostic", "value"], others))
    thresholds = diagnostics.get("thresholds") or {}
    if thresholds:
        rows = [[f"<td><code>{_e(key)}</code></td>", _value_cell(value)] for key, value in thresholds.items()]
        parts.append("<h3>Warning thresholds</h3>" + _table(["threshold", "value"], rows))
    return "\n".join(parts)


def _skipped_section(skipped: dict[str, Any], quarantine_href: str | None) -> str:
    count = skipped.get("n_episodes", 0)
    if not count:
        return '<h2 id="skipped">Skipped episodes</h2><p>None: every episode of the logs was evaluated.</p>'
    where = ""
    quarantine = skipped.get("quarantine")
    if quarantine:
        link = f"<code>{_e(quarantine)}</code>"
        if quarantine_href:
            link = f'<a href="{_e(quarantine_href)}">{link}</a>'
        where = f" Their rows are in the quarantine file {link}."
    episodes = skipped.get("episodes") or []
    rows = [[f"<td>{_e(e.get('episode_id'))}</td>", f"<td>{_e(e.get('reason', ''))}</td>"]
            for e in episodes[:MAX_SKIPPED_ROWS]]
    more = f"<p>... and {len(episodes) - MAX_SKIPPED_ROWS:,} more.</p>" if len(episodes) > MAX_SKIPPED_ROWS else ""
    n_rows = skipped.get("n_rows")
    rows_text = f" ({n_rows:,} rows)" if isinstance(n_rows, int) else ""
    return (f'<h2 id="skipped">Skipped episodes</h2><p>{count:,} episodes{rows_text} failed a check and were set '
            f"aside, not evaluated.{where}</p>" + _table(["episode", "reason"], rows) + more)


def _settings_section(document: dict[str, Any], command: str | None) -> str:
    parts = ['<h2 id="settings">Command and settings</h2>']
    if command:
        parts.append(f"<pre>{_e(command)}</pre>")
    settings = dict(document.get("settings") or {})
    for key in ("logs", "env", "target", "compare", "n_rows", "n_episodes_read", "steps_per_second"):
        if document.get(key) is not None:
            settings.setdefault(key, document[key])
    settings.setdefault("mcrl_version", __version__)
    rows = [[f"<td><code>{_e(key)}</code></td>", _value_cell(value)] for key, value in settings.items()]
    parts.append(_table(["setting", "value"], rows))
    return "\n".join(parts)


def _per_step(key: str, value: Any) -> bool:
    return key.endswith("_t") and isinstance(value, list | tuple)


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    head = "".join(f"<th>{_e(h)}</th>" for h in header)
    body = "".join(f"<tr>{''.join(cells)}</tr>" for cells in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _figure_html(href: str | None, caption: str) -> str:
    if not href:
        return ""
    return (f'<figure><img src="{_e(href)}" alt="{_e(caption)}"><figcaption>{_e(caption)}</figcaption>'
            "</figure>")


def _value_cell(value: Any) -> str:
    if isinstance(value, bool) or value is None:
        return f"<td>{_e('-' if value is None else str(value).lower())}</td>"
    if isinstance(value, int | float):
        return _num(value)
    if isinstance(value, list | tuple | dict) and not value:
        return "<td>none</td>"
    if isinstance(value, list | tuple) and all(isinstance(v, str) for v in value):
        return f"<td>{_e(', '.join(value))}</td>"
    if isinstance(value, dict) and all(isinstance(v, int | float) or v is None for v in value.values()):
        return f'<td class="num">{_e(", ".join(f"{k}: {_number(v)}" for k, v in value.items()))}</td>'
    if isinstance(value, list | tuple) and all(isinstance(v, dict) for v in value):
        return f"<td>{_records_table(value)}</td>"
    if isinstance(value, list | tuple | dict):
        return f"<td><code>{_e(json.dumps(value))}</code></td>"
    return f"<td>{_e(value)}</td>"


def _records_table(records: Sequence[dict[str, Any]]) -> str:
    """A small table of records (examples of a diagnostic): one column per key."""
    keys = list(dict.fromkeys(key for record in records for key in record))
    rows = [[_value_cell(record.get(key)) for key in keys] for record in records]
    return _table(keys, rows).replace("<table>", '<table class="inner">', 1)


def _num(value: Any, percent: bool = False) -> str:
    if percent and isinstance(value, int | float):
        return f'<td class="num">{100 * value:g}%</td>'
    return f'<td class="num">{_e(_number(value))}</td>'


def _number(value: Any) -> str:
    """A number for people: 4 decimals in [1e-3, 1e6), else 4 significant digits; ``-`` for None."""
    if value is None:
        return "-"
    if isinstance(value, bool) or not isinstance(value, int | float):
        return str(value)
    if isinstance(value, int):
        return f"{value:,}"
    if not math.isfinite(value):
        return "-"
    if value == 0 or 1e-3 <= abs(value) < 1e6:
        return f"{value:,.4f}"
    return f"{value:.4g}"


def _e(value: Any) -> str:
    return html.escape(str(value), quote=True)


# ----------------------------------------------------------------------------------------------------------------
# Writing


def write_report(out_dir: str | Path, document: dict[str, Any], episode_log_weights: np.ndarray, *,
                 command: str | None = None) -> dict[str, Path]:
    """Write the figures and ``index.html`` of an evaluation into ``out_dir`` (made if missing).

    Args:
        out_dir: the report folder.
        document: the evaluation document of ``mcrl evaluate --json`` (plain JSON data).
        episode_log_weights: float64 ``[n_episodes]``, ``log w_e`` of the evaluated episodes (after clipping and
            truncation, see :func:`episode_log_weights`).
        command: the command line, shown on the page.

    Returns:
        ``{"index": path, "weights": path, "ess": path, "estimates": path[, "comparison": path]}``.
    """
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise McrlInputError(f"report folder {out}: {error.strerror or error}") from None
    diagnostics = document.get("diagnostics") or {}
    target = plain_text(document.get("target", "target"))
    figures = {
        "weights": weights_figure(episode_log_weights, diagnostics, f"Importance weights of {target}"),
        "ess": ess_figure(diagnostics, f"Effective sample size over time steps ({target})"),
        "estimates": estimates_figure(document.get("estimates") or {}, f"Estimates of the value of {target}"),
    }
    if document.get("comparison"):
        figures["comparison"] = comparison_figure(document["comparison"], "Comparison of the two targets")
    paths: dict[str, Path] = {}
    try:
        for key, fig in figures.items():
            paths[key] = save_figure(fig, out / FIGURE_FILES[key])
        quarantine = (document.get("skipped") or {}).get("quarantine")
        href = _relative_href(quarantine, out) if quarantine else None
        page = index_html(document, {key: FIGURE_FILES[key] for key in paths}, command=command,
                          quarantine_href=href)
        paths["index"] = out / INDEX
        paths["index"].write_text(page, encoding="utf-8")
    except OSError as error:
        raise McrlInputError(f"report folder {out}: cannot write ({error.strerror or error})") from None
    return {"index": paths.pop("index"), **paths}


def _relative_href(path: str, page_dir: Path) -> str:
    """The link from a page in ``page_dir`` to ``path`` (relative, forward slashes)."""
    relative = os.path.relpath(Path(path).resolve(), page_dir.resolve())
    return Path(relative).as_posix()
