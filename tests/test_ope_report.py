"""The ``mcrl evaluate --report`` folder: the numbers behind its figures, its page, and the page in a browser.

The figure helpers are checked on weights chosen by hand; the page on a document built by hand (escaping, relative
links, nothing fetched) and on a real evaluation of simulated Blackjack logs, rendered by headless Chromium when a
binary is installed (CI installs it with ``apt-get install -y chromium``).
"""

from __future__ import annotations

import math
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from mcrl._core.errors import McrlInputError
from mcrl._core.spaces import StateSpace
from mcrl.episodes._batch import EpisodeBatch
from mcrl.ope._data import OffPolicyBatch
from mcrl.ope._estimators import episode_log_weights
from mcrl.plots import _report

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
PLOT_BLUE = np.array([0x1F, 0x77, 0xB4]) / 255  # matplotlib's C0, the first estimate's colour


def tiny_batch(target_logp: np.ndarray, behavior_logp: np.ndarray, offsets: list[int]) -> OffPolicyBatch:
    n_steps = len(target_logp)
    ends = np.zeros(n_steps, bool)
    ends[np.asarray(offsets[1:]) - 1] = True
    episodes = EpisodeBatch(np.asarray(offsets), np.zeros(n_steps), np.zeros(n_steps), np.zeros(n_steps), ends,
                            np.zeros(n_steps, bool), behavior_logp, StateSpace.discrete(1), 1)
    return OffPolicyBatch(episodes, target_logp)


# ------------------------------------------------------------------------------------ numbers behind figures


def test_top_weight_share_by_hand():
    log_w = np.array([0.0, math.log(3.0), -np.inf, math.log(4.0)])  # w = 1, 3, 0, 4: total 8, heaviest 4, 3, 1
    np.testing.assert_allclose(_report.top_weight_share(log_w), [4 / 8, 7 / 8, 1.0], rtol=1e-15)
    assert _report.top_weight_share(np.array([-np.inf, -np.inf])).size == 0


def test_log10_weights_counts_the_zero_weights_apart():
    log10_w, n_zero = _report.log10_weights(np.array([math.log(10.0), -np.inf, math.log(100.0), 0.0]))
    np.testing.assert_allclose(log10_w, [1.0, 2.0, 0.0], atol=1e-15)
    assert n_zero == 1


def test_episode_log_weights_clip_each_ratio_and_cap_the_product():
    # episode 0: two steps with pi = 1, b = 1/2 (rho = 2 each, w = 4); episode 1: the target never acts so (w = 0)
    half = math.log(0.5)
    data = tiny_batch(np.array([0.0, 0.0, -np.inf]), np.full(3, half), [0, 2, 3])
    assert np.exp(episode_log_weights(data)).tolist() == pytest.approx([4.0, 0.0])
    assert np.exp(episode_log_weights(data, clip=1.5)).tolist() == pytest.approx([2.25, 0.0])
    assert np.exp(episode_log_weights(data, truncate=3.0)).tolist() == pytest.approx([3.0, 0.0])
    assert np.exp(episode_log_weights(data, clip=1.5, truncate=3.0)).tolist() == pytest.approx([2.25, 0.0])
    with pytest.raises(McrlInputError, match="clip must be a number > 0 and finite, got 0"):
        episode_log_weights(data, clip=0)


def test_ten_thousand_step_weights_stay_in_log_space():
    # w = 2^10000 overflows float64 a thousand times over; its log and its share of the weight do not
    n = 10_000
    data = tiny_batch(np.r_[np.zeros(n), 0.0], np.r_[np.full(n, math.log(0.5)), 0.0], [0, n, n + 1])
    log_w = episode_log_weights(data)
    assert log_w == pytest.approx([n * math.log(2.0), 0.0], rel=1e-12)
    assert _report.top_weight_share(log_w).tolist() == [1.0, 1.0]
    log10_w, _ = _report.log10_weights(log_w)
    assert log10_w[0] == pytest.approx(n * math.log10(2.0), rel=1e-12)
    fig = _report.weights_figure(log_w, {"ess": 1.0, "ess_fraction": 0.5}, "long episodes")
    assert len(fig.axes) == 2


def test_the_difference_axis_always_shows_the_zero_line():
    # a difference clearly below 0 (stick20 - stick17): the line the decision is made against stays in view
    side = {"value": -0.3, "ci": [-0.33, -0.27], "confidence_level": 0.95}
    comparison = {"estimator": "wis", "a": side | {"target": "stick20"},
                  "b": side | {"target": "stick17", "value": -0.03, "ci": [-0.05, -0.01]},
                  "difference": -0.275, "ci": [-0.30, -0.25], "confidence_level": 0.95}
    difference_ax = _report.comparison_figure(comparison, "stick20 against stick17").axes[1]
    low, high = difference_ax.get_xlim()
    assert low < -0.30 and 0.0 < high  # the interval and 0, with a margin
    zero_lines = [line for line in difference_ax.lines if list(line.get_xdata()) == [0.0, 0.0]]
    assert len(zero_lines) == 1


def test_targets_with_dollar_signs_are_drawn_as_written(tmp_path):
    """matplotlib reads text between two ``$`` as TeX: a target ``pay_$5_to_$10`` stopped the report with a parse
    error (and the JSON of the evaluation was never written); ``a$b$c`` was drawn in math italics."""
    side = {"value": -0.3, "ci": [-0.33, -0.27], "confidence_level": 0.95}
    comparison = {"estimator": "wis", "a": side | {"target": "pay_$5_to_$10"}, "b": side | {"target": "a$b$c"},
                  "difference": 0.0, "ci": [-0.02, 0.02], "confidence_level": 0.95}
    document = hand_document() | {"target": "pay_$5_to_$10", "comparison": comparison}
    paths = _report.write_report(tmp_path, document, np.log(np.array([0.5, 1.0, 2.0])))
    assert paths["comparison"].stat().st_size > 0 and paths["weights"].stat().st_size > 0
    figure = _report.comparison_figure(comparison, "comparison")
    labels = [label.get_text() for label in figure.axes[0].get_yticklabels()]
    assert labels == [r"pay_\$5_to_\$10", r"a\$b\$c"]  # escaped: drawn as the user wrote them


def test_steps_where_every_weight_is_zero_are_marked_not_dropped_off_the_log_axis():
    """ESS_t = 0 has no place on a log axis: the line fell off it, reading as "ESS reaches 0 a step earlier"."""
    diagnostics = {"ess_t": [400.0, 100.0, 0.0, 0.0], "n_running_t": [500, 200, 50, 10], "n_episodes": 500}
    ax = _report.ess_figure(diagnostics, "ESS").axes[0]
    ess_line = next(line for line in ax.lines if line.get_label().startswith("Kish ESS"))
    assert np.isnan(ess_line.get_ydata()[2:]).all() and list(ess_line.get_ydata()[:2]) == [400.0, 100.0]
    marks = next(line for line in ax.lines if line.get_gid() == "ess-zero")
    assert list(marks.get_xdata()) == [2, 3] and (marks.get_ydata() > ax.get_ylim()[0]).all()


# ------------------------------------------------------------------------------------------------- the page


def hand_document() -> dict:
    estimate = {"value": -0.27726, "standard_error": 0.0123, "ci": [-0.3, None], "ci_method": "hcope",
                "confidence_level": 0.95, "n_episodes": 500, "assumptions": ["coverage", "independent episodes"],
                "notes": ["c = 3 chosen on 25 episodes"]}
    return {
        "logs": "logs/<sessions>.parquet", "target": "new<script>alert(1)</script>", "env": "Blackjack-v1",
        "n_episodes": 500, "n_steps": 700, "seconds": 0.5,
        "estimates": {"ois": estimate},
        "diagnostics": {"n_episodes": 500, "ess": 123.4, "ess_fraction": 0.2468, "max_weight": 0.01,
                        "weight_quantiles": {"50%": 0.0, "90%": 2.5}, "ess_t": [400.0, 100.0],
                        "n_running_t": [500, 200], "support_violation_examples": [{"state": [13, 2, 1], "visits": 4}],
                        "thresholds": {"ess_min": 100.0}},
        "warnings": [{"code": "low_ess", "message": "ESS below 100 & falling", "value": 12.0, "threshold": 100.0}],
        "skipped": {"n_episodes": 2, "n_rows": 5, "episodes": [{"episode_id": 7, "reason": "reward is NaN"}],
                    "quarantine": "report/quarantine.parquet"},
        "settings": {"gamma": 1.0, "clip": None},
    }


def test_page_escapes_text_and_links_only_relative_files():
    page = _report.index_html(hand_document(), {"estimates": "estimates.png", "weights": "weights.png"},
                              command="mcrl evaluate 'logs/<sessions>.parquet' --target x", quarantine_href="q.parquet")
    assert "<script" not in page and "&lt;script&gt;" in page
    assert "ESS below 100 &amp; falling" in page
    assert "-0.2773" in page and "-0.3000" in page and "0.0123" in page
    links = re.findall(r'(?:src|href)="([^"]*)"', page)
    assert sorted(links) == ["estimates.png", "q.parquet", "weights.png"]
    assert "://" not in page  # nothing fetched from the network
    assert "reward is NaN" in page and "2 episodes (5 rows)" in page
    assert 'id="comparison"' not in page
    assert "c = 3 chosen on 25 episodes" in page and "coverage" in page


def test_numbers_for_people():
    assert _report._number(None) == "-"
    assert _report._number(1234567) == "1,234,567"
    assert _report._number(-0.277262) == "-0.2773"
    assert _report._number(1.5e-7) == "1.5e-07"
    assert _report._number(2.5e9) == "2.5e+09"
    assert _report._number(0.0) == "0.0000"
    assert _report._shared([["a", "b", "c"], ["c", "a"], ["a", "c", "d"]]) == ["a", "c"]
    assert _report._shared([["a"]]) == []


# ------------------------------------------------------------------------------- a real report in a browser


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> tuple[Path, dict]:
    from mcrl.cli import _evaluate as out
    from mcrl.envs._policy_specs import policy_from_spec
    from mcrl.envs._registry import make
    from mcrl.envs._rollouts import simulate
    from mcrl.logs._parquet import write_episodes
    from mcrl.ope._diagnostics import diagnose
    from mcrl.ope._evaluation import Evaluation
    from mcrl.ope._intervals import compare_targets, evaluate_estimators
    from mcrl.ope._loading import load_for_evaluation

    directory = tmp_path_factory.mktemp("ope-report")
    env = make("Blackjack-v1")
    target, other = policy_from_spec("stick20", env), policy_from_spec("stick17", env)
    logs = write_episodes(simulate(env, policy_from_spec("uniform", env), 3000, seed=4), directory / "logs.parquet",
                          env_id=env.id)
    loaded = load_for_evaluation(logs, target, env=env)
    estimates = evaluate_estimators(loaded.data, ci="t")
    comparison = compare_targets(loaded.data, OffPolicyBatch.from_policy(loaded.data.episodes, other), ci="t")
    evaluation = Evaluation.of_loaded(loaded, estimates, diagnose(loaded.data), 1.0)
    document = out.evaluation_document(logs, env, evaluation, {}, {"ci": "t"}, comparison=comparison,
                                       compare="stick17")
    log_w = episode_log_weights(loaded.data)
    paths = _report.write_report(directory / "report", document, log_w,
                                 command="mcrl evaluate logs.parquet --target stick20 --compare stick17 --ci t")
    return paths["index"], document, log_w


def test_report_folder_holds_the_figures_the_page_shows(report):
    index, document, log_w = report
    d = document["diagnostics"]
    # the figures' weights are the diagnostics' weights
    assert _report.top_weight_share(log_w)[0] == pytest.approx(d["max_weight"], rel=1e-12)
    assert _report.log10_weights(log_w)[1] == d["zero_weight_episodes"]
    page = index.read_text()
    images = re.findall(r'<img src="([^"]+)"', page)
    assert sorted(images) == ["comparison.png", "ess_over_time.png", "estimates.png", "weights.png"]
    for name in images:
        assert (index.parent / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for name, e in document["estimates"].items():
        assert f"<b>{name}</b>" in page and _report._number(e["value"]) in page
    assert _report._number(document["comparison"]["difference"]) in page


def chromium() -> str:
    for name in CHROMIUM_NAMES:
        found = shutil.which(name)
        if found:
            return found
    pytest.skip("no Chromium binary found (chromium, chromium-browser, google-chrome): the report's rendering is "
                "not checked; install it with apt-get install -y chromium")


def headless(binary: str, profile: Path, *args: str) -> subprocess.CompletedProcess:
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={profile}"]
    return subprocess.run([binary, *flags, *args], capture_output=True, text=True, timeout=180)


def test_page_renders_in_headless_chromium(report, tmp_path):
    import matplotlib.image

    binary = chromium()
    index, document, _ = report
    dom = headless(binary, tmp_path / "profile-dom", "--dump-dom", index.as_uri())
    assert dom.returncode == 0, dom.stderr[-2000:]
    assert "Off-policy evaluation of" in dom.stdout and "stick20" in dom.stdout
    for e in document["estimates"].values():
        assert _report._number(e["value"]) in dom.stdout
    shot = tmp_path / "page.png"
    rendered = headless(binary, tmp_path / "profile-shot", f"--screenshot={shot}", "--window-size=1200,2400",
                        index.as_uri())
    assert rendered.returncode == 0 and shot.is_file(), rendered.stderr[-2000:]
    pixels = matplotlib.image.imread(shot)[..., :3]
    assert pixels.shape[:2] == (2400, 1200)
    # the estimates figure was loaded and drawn: the first estimate's colour fills many pixels of the page (its CSS
    # has no such colour), and the page is not blank
    blue = np.all(np.abs(pixels - PLOT_BLUE) < 0.05, axis=-1)
    assert blue.sum() > 200
    assert (pixels.std(axis=(0, 1)) > 0.05).all()
