"""``mcrl evaluate LOGS --target P``: off-policy evaluation of logged episodes in memory, streamed (``--stream``),
partitioned (``--executor``) or over seeds (``--seeds``), with the report (``--report``); docs/ope-cli.md.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import numpy as np
import typer

from mcrl._core.errors import McrlInputError
from mcrl._core.jsonable import json_ready
from mcrl._core.spaces import StateSpace
from mcrl.cli import _render as out
from mcrl.cli._console import command_stdout, emit_json, note, rich_console, say, say_on_stderr, spinner
from mcrl.cli._options import (
    BadEpisode,
    ConfidenceLevel,
    EnvOptions,
    ExecutorName,
    Gamma,
    IntervalMethod,
    JsonFlag,
    RayAddress,
    RewardModel,
    Seed,
    SeedsOption,
    TargetOutput,
    check_executor_options,
    check_not_an_input,
    make_env,
    refuse_options,
)
from mcrl.ope._names import BOUND_METHODS, BOUNDED_ESTIMATORS, DOUBLY_ROBUST, EXPECTED_ESTIMATORS
from mcrl.policies._functions import is_function_spec

if TYPE_CHECKING:
    from rich.console import Console

def evaluate(
    logs: Annotated[Path, typer.Argument(
        metavar="LOGS", help="Logged episodes: a .parquet file or a folder of them, a .csv, or JSON Lines (.jsonl); "
                             "CSV and JSON Lines may be compressed (.gz, .bz2, .zst).")],
    target: Annotated[str | None, typer.Option(
        metavar="P", help="The target policy: a built-in (uniform, random, stick12..stick21) or a .json/.parquet "
                          "policy file, over the env of --env or of the logs' metadata; or a function of the "
                          "observations, FILE.py:FUNCTION, package.module:FUNCTION or MODEL.onnx (observations "
                          "[n, d] -> probabilities [n, k]; docs/production-logs.md).")] = None,
    target_output: Annotated[TargetOutput, typer.Option(
        help="What a function or ONNX target returns: probs (each row sums to 1) or logits (softmaxed).")]
    = TargetOutput.probs,
    q_model: Annotated[str | None, typer.Option(
        metavar="Q", help="The Q model of dr and wdr as a function of the observations: FILE.py:FUNCTION, "
                          "package.module:FUNCTION or MODEL.onnx (observations [n, d] -> action values [n, k]); "
                          "V(s) from the target's probabilities. 'fitted' or 'fitted:FEATURES' (e.g. "
                          "fitted:polynomial:2) with a target function: a linear Q fitted on the logs (fitted-Q "
                          "evaluation, cross-fitted). Default: Q cross-fitted on the logs (table targets).")] = None,
    cross_fit_splits: Annotated[int | None, typer.Option(
        min=1, metavar="K", help="The random two-fold splits a Q cross-fitted on the logs (dr, wdr of table "
                                 "targets, --q-model fitted) is averaged over. Default: for a table target 32 up to "
                                 "31,250 logged steps, 8 at 125,000, 1 from 1,000,000; 1 for --q-model fitted "
                                 "(docs/ope-estimators.md).")] = None,
    target_column: Annotated[str | None, typer.Option(
        metavar="COL", help="Instead of --target: the logs' precomputed target probabilities (target_prob) or "
                            "log-probabilities (target_logp) of the logged actions; rename a column with "
                            "--column target_prob=NAME.")] = None,
    env_id: Annotated[str | None, typer.Option(
        "--env", metavar="ENV", help="The environment of the logs (default: the one their metadata records).")]
    = None,
    env_option: EnvOptions = None,
    column: Annotated[list[str] | None, typer.Option(
        metavar="CANON=NAME", help="The logs' name of a standard column (repeatable): --column episode_id=session "
                                   "--column behavior_prob=propensity.")] = None,
    estimators: Annotated[str | None, typer.Option(
        metavar="LIST", help="Comma-separated estimators: on-policy, ois, wis, pdis, wpdis, dr, wdr, and the "
                             "expected per-decision epdis, wepdis (--target only; normal intervals). Default: "
                             "ois,wis,pdis,wpdis,dr,wdr with a policy, without dr,wdr with --target-column, ois with "
                             "--ci bernstein or hcope.")] = None,
    reward_model: Annotated[RewardModel | None, typer.Option(
        help="Expected rewards of epdis / wepdis: env (the environment's exact model), fitted (mean rewards "
             "cross-fitted on the logs with --seed), auto (env when it has a model, else fitted). Default auto.")]
    = None,
    ci: Annotated[IntervalMethod | None, typer.Option(
        "--ci", help="Confidence interval: episode bootstrap (BCa or percentile), Student t, Student t with "
                     "jackknife standard errors (t-jackknife), empirical Bernstein, or the one-sided high-confidence "
                     "lower bound (hcope). Default auto: t-jackknife up to 2,000 episodes, then bootstrap-bca while "
                     "steps x resamples is at most 1e8, else t (docs/ope-estimators.md); t with --stream (its only "
                     "method).")] = None,
    confidence_level: ConfidenceLevel = 0.95,
    gamma: Gamma = 1.0,
    clip: Annotated[float | None, typer.Option(
        metavar="C", help="Clip every per-step ratio pi/b at C > 0 (lowers variance, adds a bias that the output "
                          "states).")] = None,
    truncate: Annotated[float | None, typer.Option(
        metavar="W", help="Cap the cumulative importance weights at W > 0 (bias stated in the output).")] = None,
    return_range: Annotated[str | None, typer.Option(
        metavar="LOW,HIGH", help="Bounds of an episode's return for --ci bernstein / hcope and for the logit "
                                 "scale of wis under t-jackknife or auto (default: the logs' smallest and largest "
                                 "return).")] = None,
    resamples: Annotated[int | None, typer.Option(
        min=100, metavar="N", help="Bootstrap resamples (default 2000): with --ci bootstrap-bca, bootstrap-percentile "
                                   "or auto (which may choose the bootstrap).")] = None,
    compare: Annotated[str | None, typer.Option(
        metavar="P2", help="A second target policy: both values and a paired interval of target - P2.")] = None,
    compare_estimator: Annotated[str | None, typer.Option(
        metavar="E", help="The estimator of the --compare comparison. Default wis.")] = None,
    on_bad_episode: Annotated[BadEpisode, typer.Option(
        help="error: stop at the first bad row; skip: set bad episodes aside in a quarantine file and count "
             "them.")] = BadEpisode.error,
    quarantine: Annotated[Path | None, typer.Option(
        metavar="FILE.parquet", help="Quarantine file of --on-bad-episode skip (default: quarantine.parquet in the "
                                     "--report folder, else _NAME.quarantine.parquet beside the logs, NAME the "
                                     "log's file or folder name: a log folder's reader skips names starting with "
                                     "_).")] = None,
    report: Annotated[Path | None, typer.Option(
        metavar="DIR", help="Write PNG plots and an index.html report into this folder.")] = None,
    stream: Annotated[bool, typer.Option(
        "--stream", help="Evaluate in one pass over the log's row groups and files, in memory that does not grow "
                         "with the log: t intervals only, no --compare or --report (docs/ope-scale.md).")] = False,
    seed: Seed = 0,
    json_output: JsonFlag = False,
    seeds: SeedsOption = 1,
    executor: Annotated[ExecutorName | None, typer.Option(
        "--executor", help="Evaluate the files of a Parquet folder as partitions on local (this machine's cores) or "
                           "ray (pip install 'mcrl[ray]'); with --seeds, where the seeds run.")] = None,
    ray_address: RayAddress = None,
) -> None:
    """Off-policy evaluation: estimate a target policy's value from logged episodes, with intervals and
    diagnostics."""
    import time

    from mcrl._core.compiled import start_numba
    from mcrl.ope._loading import load_for_evaluation

    start_numba()  # numba's own start (0.4-0.5 s) is paid by the process, not timed as the evaluation's
    started = time.perf_counter()
    if target is None and target_column is None:
        raise McrlInputError("give the target policy: either --target P or --target-column COL")
    if target is not None and target_column is not None:
        raise McrlInputError("--target and --target-column both give the target policy: give one of them")
    if quarantine is not None and on_bad_episode is not BadEpisode.skip:
        raise McrlInputError("--quarantine names the file of --on-bad-episode skip; give that too, or leave it out")
    if compare_estimator is not None and compare is None:
        raise McrlInputError("--compare-estimator is the estimator of --compare P2; give that too, or leave it out")
    compare_estimator = compare_estimator or "wis"
    check_executor_options(executor, ray_address)
    check_not_an_input(quarantine, "--quarantine", {"the logs": logs, "the target policy's file": target,
                                                    "the --compare policy's file": compare,
                                                    "the Q model's file": q_model}, hidden_in_logs="the logs")
    names = column_mapping(column or [])
    function_target = target is not None and is_function_spec(target)
    check_function_options(function_target, target_output, q_model, target_column, compare=compare,
                           scaled=seeds > 1 or executor is not None, estimators=estimators, stream=stream)
    fitted_q = fitted_q_option(q_model, function_target, stream)
    expected = check_expected_options(estimators, column_target=target_column is not None, stream=stream,
                                          scaled=seeds > 1 or executor is not None,
                                          compare_estimator=compare_estimator,
                                          reward_model=reward_model and reward_model.value, clip=clip,
                                          truncate=truncate)
    if seeds > 1 or executor is not None:  # multi-seed runs and partitioned evaluation: docs/scaling.md
        unsupported = {"--compare": compare, "--report": report, "--quarantine": quarantine, "--stream": stream,
                       "--on-bad-episode skip": on_bad_episode is BadEpisode.skip,
                       "--cross-fit-splits": cross_fit_splits is not None}
        return scaled_evaluate(logs, target=target, target_column=target_column, env_id=env_id, env_option=env_option,
                               names=names, estimators=estimators, ci=ci, confidence_level=confidence_level,
                               gamma=gamma, clip=clip, truncate=truncate, return_range=return_range,
                               resamples=resamples, seed=seed, seeds=seeds, executor=executor,
                               ray_address=ray_address, json_output=json_output, unsupported=unsupported)
    if stream:
        check_streaming_options(ci, compare, report, cross_fit_splits)
    ci = ci or (IntervalMethod.t if stream else IntervalMethod.auto)
    chosen = chosen_estimators(estimators, target_column is not None or (function_target and q_model is None),
                               ci.value)
    check_interval_options(ci.value, "--stream (Student t intervals only)" if stream else f"--ci {ci.value}", chosen,
                           compare_estimator if compare is not None else None, resamples, return_range)
    bounds = parsed_return_range(return_range)
    check_evaluation_options(chosen, ci, confidence_level, clip, truncate, target_column is not None,
                             compare_estimator if compare is not None else None)

    fits_q = set(chosen + ((compare_estimator,) if compare is not None else ())) & set(DOUBLY_ROBUST)
    refuse_options(f"--estimators {','.join(chosen)}", {"--q-model": q_model is not None and not fits_q,
                                                         "--cross-fit-splits": cross_fit_splits is not None
                                                         and not fits_q}, why="only dr and wdr use a Q")
    if cross_fit_splits is not None and q_model is not None and not fitted_q:
        raise McrlInputError(f"--cross-fit-splits does not apply with --q-model {q_model}: that Q is given, not fitted "
                             "on the logs")
    if compare is not None and target is None:
        raise McrlInputError("--compare needs --target (a policy), not --target-column")
    env, recorded = evaluation_env(logs, env_id, env_option, needed=target is not None and not function_target)
    requested = (reward_model or RewardModel.auto).value if expected else None
    reward_env = expected_reward_env(requested, env) if expected else None
    quarantine_path = quarantine_file(logs, quarantine, report) if on_bad_episode is BadEpisode.skip else None
    policies, functions = {}, {}
    if function_target:
        from mcrl.policies._functions import load_function

        functions["target"] = load_function(target, role="target")
        if q_model is not None:
            functions["q_model"] = q_model if fitted_q else load_function(q_model, role="q-model")
    elif target is not None:
        from mcrl.envs._policy_specs import policy_from_spec

        policies = {"target": policy_from_spec(target, policy_spaces(logs, env, recorded, target))}
        if compare is not None:
            policies["compare"] = policy_from_spec(compare, policy_spaces(logs, env, recorded, compare))
    if q_model is not None and not function_target:
        from mcrl.policies._functions import load_function

        functions["q_model"] = load_function(q_model, role="q-model")
    scored_by = functions.get("target") or (policies["target"] if target is not None else
                                            target_column_spec(target_column))
    reading = dict(columns=names or None, on_bad_episode=on_bad_episode.value, quarantine_path=quarantine_path,
                   env=env, q_model=functions.get("q_model"), target_output=target_output.value)
    if stream:
        document = stream_evaluation(logs, scored_by, chosen, started, reading, confidence_level=confidence_level,
                                     gamma=gamma, clip=clip, truncate=truncate, seed=seed, names=names)
        print_or_emit_evaluation(document, json_output)
        return
    with spinner(f"reading {logs}"):
        loaded = load_for_evaluation(logs, scored_by, **reading)
    timings = {"load": time.perf_counter() - started}
    from mcrl.ope._intervals import DEFAULT_RESAMPLES

    options = dict(ci=ci.value, confidence_level=confidence_level, gamma=gamma, clip=clip, truncate=truncate,
                   n_resamples=resamples or DEFAULT_RESAMPLES, cross_fit_splits=cross_fit_splits)
    estimates, comparison, diagnostics = run_evaluation(loaded.data, chosen, options, bounds, policies, seed,
                                                        compare_estimator, timings, (requested, reward_env))
    seconds = time.perf_counter() - started
    settings = {"estimators": list(chosen), **options, "return_range": bounds, "seed": seed,
                "on_bad_episode": on_bad_episode.value, "columns": names,
                "compare_estimator": compare_estimator if compare is not None else None, "stream": False,
                "reward_model": requested,
                **used_settings(loaded.data, chosen, options, compare_estimator if compare is not None else None)}
    from mcrl.ope._evaluation import Evaluation

    standard = {name: estimate for name, estimate in estimates.items() if not isinstance(estimate, dict)}
    evaluation = Evaluation.of_loaded(loaded, standard, diagnostics, seconds)
    records = {name: e if isinstance(e, dict) else e.to_dict() for name, e in estimates.items()}
    document = evaluation_document(logs, env, evaluation, timings, settings, estimates=records,
                                   comparison=comparison, compare=compare)
    if report is not None:
        start = time.perf_counter()
        document["report"] = write_evaluation_report(report, document, loaded.data, clip, truncate)
        document["timings"]["report"] = time.perf_counter() - start
    print_or_emit_evaluation(document, json_output)


def print_or_emit_evaluation(document: dict[str, Any], json_output: bool) -> None:
    """The JSON document, or the tables (whose report lists the warnings too), on stdout; then each warning as a
    ``warning:`` line on stderr."""
    if json_output:
        emit_json(document)
    else:
        print_evaluation(rich_console(), document)
    warnings_on_stderr(document, json_output)


def warnings_on_stderr(document: dict[str, Any], json_output: bool) -> None:
    """One ``warning: MESSAGE`` line on stderr per warning of the document, as every command gives them; not when
    the tables, which list them, went to the terminal (a person would read each twice)."""
    if not json_output and command_stdout().isatty():  # sys.stdout is stderr while a command runs
        return
    for item in document["warnings"]:
        say_on_stderr(f"warning: {item['message']}")


RESAMPLING_INTERVALS = ("auto", "bootstrap-bca", "bootstrap-percentile")
"""The ``--ci`` methods that may resample episodes (``auto`` may choose the bootstrap): those ``--resamples`` is
for."""
RESAMPLES_WHY = ("only the bootstrap resamples episodes (--ci bootstrap-bca or bootstrap-percentile, or auto, "
                 "which may choose it)")
RETURN_RANGE_WHY = ("it bounds the returns of --ci bernstein and hcope, and the logit scale of wis under t-jackknife "
                    "(or auto, which may choose it)")


def check_interval_options(ci: str, what: str, chosen: Sequence[str], compare_estimator: str | None,
                           resamples: int | None, return_range: str | None) -> None:
    """McrlInputError for ``--resamples`` or ``--return-range`` given where the interval ``ci`` (``what`` names the
    option that fixed it) of the estimators ``chosen`` and of ``compare_estimator`` (None without ``--compare``)
    would not use it."""
    standard, _ = split_estimators(chosen)
    interval_of = (*standard, *(() if compare_estimator is None else (compare_estimator,)))
    refuse_options(what, {"--resamples": resamples is not None and ci not in RESAMPLING_INTERVALS}, RESAMPLES_WHY)
    refuse_options(f"--estimators {','.join(chosen)}", {"--resamples": resamples is not None and not interval_of},
                   "epdis and wepdis give normal intervals; nothing is resampled")
    bounded = ci in BOUND_METHODS or (ci in ("t-jackknife", "auto") and "wis" in interval_of)
    without = " without wis" if ci in ("t-jackknife", "auto") else ""
    refuse_options(what + without, {"--return-range": return_range is not None and not bounded}, RETURN_RANGE_WHY)


def used_settings(data, chosen: Sequence[str], options: dict[str, Any], compare_estimator: str | None
                  ) -> dict[str, Any]:
    """The ``settings`` entries of what the run used: ``n_resamples`` (None when its interval cannot resample) and
    ``cross_fit_splits``, the splits its cross-fitted Q was averaged over (the default when not given; None when no
    Q was cross-fitted)."""
    from mcrl.ope._intervals import cross_fit_splits_used

    standard, _ = split_estimators(chosen)
    interval_of = (*standard, *(() if compare_estimator is None else (compare_estimator,)))
    resampled = options["ci"] in RESAMPLING_INTERVALS and bool(interval_of)
    return {"n_resamples": options["n_resamples"] if resampled else None,
            "cross_fit_splits": cross_fit_splits_used(data, interval_of, options["cross_fit_splits"])}


STREAMING_REFUSALS = {
    "ci": "--stream gives Student t intervals only (from sums of fixed size); --ci {ci} needs every episode in "
          "memory: use --ci t, or drop --stream",
    "compare": "--compare is not available with --stream: its paired interval needs both targets' terms for every "
               "episode in memory; drop --stream",
    "report": "--report is not available with --stream: its weight figure needs every episode's importance weight, "
              "which streaming does not keep; drop --stream",
    "cross_fit_splits": "--cross-fit-splits is not available with --stream: the stream fits its Qs on the episodes "
                        "at even and at odd positions, one split; drop --stream",
}


def check_streaming_options(ci: IntervalMethod | None, compare: str | None, report: Path | None,
                            cross_fit_splits: int | None = None) -> None:
    """McrlInputError naming the first option ``--stream`` cannot honour (docs/ope-scale.md)."""
    if ci not in (None, IntervalMethod.auto, IntervalMethod.t):
        raise McrlInputError(STREAMING_REFUSALS["ci"].format(ci=ci.value))
    if compare is not None:
        raise McrlInputError(STREAMING_REFUSALS["compare"])
    if report is not None:
        raise McrlInputError(STREAMING_REFUSALS["report"])
    if cross_fit_splits is not None:
        raise McrlInputError(STREAMING_REFUSALS["cross_fit_splits"])


def stream_evaluation(logs: Path, scored_by, chosen: tuple[str, ...], started: float, reading: dict[str, Any], *,
                      confidence_level: float, gamma: float, clip: float | None, truncate: float | None, seed: int,
                      names: dict[str, str]) -> dict[str, Any]:
    """The document of ``mcrl evaluate --stream`` (the keys of the in-memory path) from
    :func:`mcrl.ope._streaming.evaluate_log`; ``reading``: the reader's arguments."""
    import dataclasses
    import time

    from mcrl.ope._streaming import evaluate_log

    env = reading["env"]
    on_bad_episode = reading["on_bad_episode"]
    with spinner(f"streaming {logs}"):
        result = evaluate_log(logs, scored_by, chosen, gamma=gamma, clip=clip, truncate=truncate,
                              confidence_level=confidence_level, **reading)
    timings = {"stream": result.seconds}
    result = dataclasses.replace(result, seconds=time.perf_counter() - started)
    fitted_q = reading["q_model"] is None and any(name in DOUBLY_ROBUST for name in chosen)
    settings = {"estimators": list(chosen), "ci": "t", "confidence_level": confidence_level, "gamma": gamma,
                "clip": clip, "truncate": truncate, "n_resamples": None, "return_range": None, "seed": seed,
                "on_bad_episode": on_bad_episode, "columns": names, "compare_estimator": None, "stream": True,
                "reward_model": None, "cross_fit_splits": 1 if fitted_q else None}  # one split: even, odd positions
    return evaluation_document(logs, env, result, timings, settings)


def check_evaluation_options(chosen: tuple[str, ...], ci: IntervalMethod, confidence_level: float, clip: float | None,
                             truncate: float | None, column_target: bool, compare_estimator: str | None) -> None:
    """McrlInputError for options the estimators would refuse, before a possibly large log is read."""
    from mcrl._core.checks import check_threshold
    from mcrl._core.stats import check_confidence_level
    from mcrl.ope._estimators import check_estimators

    standard, _ = split_estimators(chosen)
    if standard:
        check_estimators(standard)
    check_confidence_level(confidence_level)
    check_threshold(clip, "--clip")
    check_threshold(truncate, "--truncate")
    if ci in (IntervalMethod.bernstein, IntervalMethod.hcope):
        unbounded = [name for name in chosen if name not in BOUNDED_ESTIMATORS]
        if unbounded:
            raise McrlInputError(f"--ci {ci.value} needs per-episode terms of known range: it applies to "
                                 f"{' and '.join(BOUNDED_ESTIMATORS)}, not {', '.join(unbounded)}")
    if column_target and any(name in DOUBLY_ROBUST for name in chosen):
        raise McrlInputError("dr and wdr need the target policy's probabilities in every state (--target P), not "
                             "only those of the logged actions (--target-column)")
    if compare_estimator is not None:
        check_estimators((compare_estimator,))
        if ci in (IntervalMethod.bernstein, IntervalMethod.hcope):
            raise McrlInputError(f"--compare gives paired bootstrap or t intervals, not --ci {ci.value}")


def run_evaluation(data, chosen, options, bounds, policies, seed, compare_estimator, timings,
                   reward_model=(None, None)):
    """``(estimates, comparison or None, diagnostics)`` of the loaded logs; adds the stages' seconds to ``timings``.
    The comparison draws from the estimates' streams (the same Q splits and resamples), so its row of the target is
    the estimate of that estimator in ``estimates``. ``reward_model``: ``(--reward-model, the env whose model gives
    rbar or None)`` of the expected estimators."""
    import time

    from mcrl._core.rng import spawn_generators
    from mcrl.ope._data import OffPolicyBatch
    from mcrl.ope._diagnostics import diagnose
    from mcrl.ope._intervals import compare_targets, evaluate_estimators

    estimates_rng = spawn_generators(seed, 2)[0]
    standard, expected = split_estimators(chosen)
    start = time.perf_counter()
    estimates = {}
    if standard:
        with spinner(f"estimating {', '.join(standard)} with {options['ci']} intervals"):
            estimates = evaluate_estimators(data, standard, return_range=bounds, seed=estimates_rng, **options)
    if expected:
        estimates |= expected_estimates(data, expected, options, seed, *reward_model)
    estimates = {name: estimates[name] for name in chosen}
    timings["estimates"] = time.perf_counter() - start
    comparison = None
    if "compare" in policies:
        start = time.perf_counter()
        with spinner(f"comparing {policies['target'].name} with {policies['compare'].name}"):
            other = OffPolicyBatch.from_policy(data.episodes, policies["compare"])
            same_streams = spawn_generators(seed, 2)[0]  # the estimates' again: the target's row is its estimate
            comparison = compare_targets(data, other, compare_estimator, seed=same_streams, return_range=bounds,
                                         **options)
        timings["comparison"] = time.perf_counter() - start
    start = time.perf_counter()
    with spinner("diagnostics"):
        diagnostics = diagnose(data, gamma=options["gamma"], clip=options["clip"], truncate=options["truncate"])
    timings["diagnostics"] = time.perf_counter() - start
    return estimates, comparison, diagnostics


def expected_estimates(data, names: tuple[str, ...], options: dict[str, Any], seed: int, requested: str,
                       reward_env) -> dict[str, dict[str, Any]]:
    """The ``estimates`` entries of epdis / wepdis (:func:`mcrl.ope._expected.expected_per_decision`); a fitted
    table is cross-fitted on halves drawn with ``SeedSequence(seed).spawn(3)[2]``, a stream of its own."""
    import numpy as np

    from mcrl.ope._expected import expected_per_decision

    halves_seed = None if reward_env is not None else np.random.SeedSequence(seed).spawn(3)[2]
    seed_record = None if halves_seed is None else {"entropy": seed, "spawn_key": list(halves_seed.spawn_key)}
    source = "the env's model" if reward_env is not None else "a cross-fitted table"
    records = {}
    with spinner(f"estimating {', '.join(names)} with {source}"):
        for name in names:
            result = expected_per_decision(data, weighted=name == "wepdis", gamma=options["gamma"], env=reward_env,
                                           seed=halves_seed, confidence_level=options["confidence_level"])
            records[name] = expected_record(result, requested=requested, ci=options["ci"], seed=seed_record,
                                                n_truncated=data.episodes.n_truncated)
    return records


def evaluation_env(logs: Path, env_id: str | None, env_option: list[str] | None, needed: bool):
    """``(env, recorded)``: the env of ``--env``, else (when a policy needs one) the env the logs' metadata records
    if this machine knows it, else None; and the spaces that metadata records (None without it), which a policy is
    read over when there is no env (:func:`policy_spaces`)."""
    if env_id is not None:
        env = make_env(env_id, env_option)
        recorded = recorded_spaces(logs) if Path(logs).exists() else None  # a missing log is reported when read
        if recorded is not None and recorded.id == env.id and (recorded.options is not None or env_option) \
                and (recorded.options or {}) != env.options:
            played = ", ".join(f"{key}={json.dumps(value)}" for key, value in (recorded.options or {}).items())
            given = f"--env-option {' '.join(env_option)}" if env_option else f"--env {env.id} (its default options)"
            raise McrlInputError(f"{given} contradicts the options {env.id} was played with in {logs} "
                                 f"({played or 'none'}); leave out --env{' and --env-option' if env_option else ''}: "
                                 "the recorded environment is then used")
        return env, None
    if env_option:
        raise McrlInputError("--env-option needs --env")
    if not needed:
        return None, None
    from mcrl.envs._registry import is_known_environment, make

    recorded = recorded_spaces(logs)
    if recorded is not None and recorded.id is not None:
        try:
            return make(recorded.id, **(recorded.options or {})), recorded
        except McrlInputError as error:
            if is_known_environment(recorded.id):  # a known env with bad options
                raise McrlInputError(f"{logs}: the environment its metadata records: {error}") from None
    return None, recorded


def policy_spaces(logs: Path, env, recorded, spec: str):
    """What the policy ``spec`` is read over (a ``state_space``, ``n_actions`` and ``id``): ``env``, else the spaces
    the logs' metadata records (``recorded``: logs of an environment this machine does not know, such as a
    production system's), else those the policy file records (logs without metadata: CSV, JSON Lines)."""
    from mcrl.policies._files import recorded_policy_spaces

    if env is not None:
        return env
    if recorded is not None:
        return recorded
    own = recorded_policy_spaces(spec)
    if own is not None:
        return RecordedSpaces(*own)
    raise McrlInputError(f"{logs}: the logs record no environment; name it with --env to read the target policy "
                         f"{spec!r} (or give a policy file that records its state space, as mcrl.save_policy writes)")


def quarantine_file(logs: Path, given: Path | None, report: Path | None) -> Path:
    """Where skipped episodes go: ``given``, else ``quarantine.parquet`` in the report folder, else
    :func:`default_quarantine` beside the logs."""
    if given is not None:
        return given
    if report is not None:
        try:
            report.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise McrlInputError(f"report folder {report}: {error.strerror or error}") from None
        return report / "quarantine.parquet"
    return default_quarantine(logs)


def default_quarantine(logs: Path) -> Path:
    """``_NAME.quarantine.parquet`` beside ``logs`` (a file or a folder), NAME its whole name
    (``sessions.csv.gz``): one per log, and a name a log folder's reader skips (it ignores names starting with
    ``_`` or ``.``), so the file never joins the folder it lies in when that folder is read as a log."""
    name = logs.name or logs.resolve().name or "logs"
    return logs.parent / f"_{name}.quarantine.parquet"


def write_evaluation_report(report: Path, document: dict[str, Any], data, clip, truncate) -> dict[str, Any]:
    """Write the report folder; its files for the ``"report"`` entry of the document."""
    from mcrl._core.invocation import command_line
    from mcrl.ope._estimators import episode_log_weights
    from mcrl.plots._report import write_report

    with spinner(f"writing the report to {report}"):
        log_w = episode_log_weights(data, clip=clip, truncate=truncate)
        paths = write_report(report, document, log_w,
                             command=command_line())
    return {"index": str(paths["index"]), "figures": [str(p) for key, p in paths.items() if key != "index"]}


def print_evaluation(console: Console, document: dict[str, Any]) -> None:
    say(console, out.evaluation_headline(document))
    console.print(out.estimates_table(document["estimates"]))
    for line in expected_lines(document["estimates"]):
        say(console, line)
    if document.get("comparison"):
        console.print(out.comparison_table(document["comparison"]))
    console.print(out.diagnostics_table(document["diagnostics"]))
    for item in document["warnings"]:
        console.print(f"[bold yellow]warning[/] [dim]{item['code']}[/]: ", end="")
        say(console, item["message"])
    if document["behavior_policy_ids"]:
        counts = ", ".join(f"{name} ({n:,})" for name, n in document["behavior_policy_ids"].items())
        say(console, f"episodes per behaviour policy: {counts}")
    skipped = document["skipped"]
    if skipped["n_episodes"]:
        say(console, f"set aside {skipped['n_episodes']:,} episodes ({skipped['n_rows']:,} rows) in "
                     f"{skipped['quarantine']}")
    if "report" in document:
        say(console, f"wrote the report {document['report']['index']}")


TARGET_COLUMNS = ("target_prob", "target_logp")


EXPECTED_INTERVAL = (
    "normal interval value -/+ z se on the per-episode terms (with a fitted table each term includes the episode's "
    "influence through the table it helped fit; delta-method pseudo-values for wepdis): needs a finite variance and "
    "enough episodes for the central limit theorem; not valid under infinite variance")


EXPECTED_COVERAGE = ("under coverage (the behaviour gives positive probability to every action the target can take) "
                     "each step's term is replaced by its conditional expectation given the history")


def check_function_options(function_target: bool, target_output, q_model: str | None, target_column: str | None, *,
                           compare: str | None, scaled: bool, estimators: str | None, stream: bool = False) -> None:
    """McrlInputError for the options a target or Q model given as a function of the observations cannot take."""
    if target_output.value != "probs" and not function_target:
        raise McrlInputError("--target-output applies to a target given as a function or an ONNX model "
                             "(--target FILE.py:FUNCTION or MODEL.onnx)")
    if q_model is not None and target_column is not None:
        raise McrlInputError("--q-model needs the target's probability of every action (--target P or a target "
                             "function), not only that of the logged action (--target-column)")
    if not function_target and q_model is None:
        return
    what = "a target function" if function_target else "--q-model"
    if compare is not None:
        raise McrlInputError(f"--compare is not available with {what}: it compares two policy tables")
    if scaled:
        raise McrlInputError(f"--seeds and --executor are not available with {what}: evaluate the log in one "
                             "process (--stream for logs larger than memory)")
    expected = [name.strip() for name in (estimators or "").split(",") if name.strip() in EXPECTED_ESTIMATORS]
    if expected:
        raise McrlInputError(f"{', '.join(expected)} need a policy table over a finite state space, not {what}")
    doubly_robust = [name.strip() for name in (estimators or "").split(",") if name.strip() in DOUBLY_ROBUST]
    if function_target and q_model is None and doubly_robust:
        raise McrlInputError(missing_q_model_message(doubly_robust, stream))


def missing_q_model_message(doubly_robust: Sequence[str], stream: bool) -> str:
    """The refusal of ``dr`` / ``wdr`` (``doubly_robust``) asked of a target function without ``--q-model``."""
    given = "--q-model FILE.py:FUNCTION (observations -> action values [n, k])"
    add = (f"add {given}, or drop --stream for --q-model fitted (a linear Q fitted on the logs)" if stream else
           f"add --q-model fitted (a linear Q fitted on the logs) or {given}")
    needs = "need" if len(doubly_robust) > 1 else "needs"
    return f"{' and '.join(doubly_robust)} with a target function {needs} a Q model: {add}"


def fitted_q_option(q_model: str | None, function_target: bool, stream: bool) -> bool:
    """Whether ``--q-model`` asks for a Q fitted on the logs (``fitted[:FEATURES]``, checked here)."""
    from mcrl.ope._fitted_q import fitted_q_spec

    if fitted_q_spec(q_model) is None:
        return False
    if not function_target:
        raise McrlInputError("--q-model fitted is for a target function of the observations; with a policy table "
                             "dr and wdr cross-fit a tabular Q on the logs by default")
    if stream:
        raise McrlInputError("--q-model fitted needs the logs in memory (it fits Q on all of them, then evaluates): "
                             "drop --stream, or give a Q model (--q-model FILE.py:FUNCTION)")
    return True


def column_mapping(items: Sequence[str]) -> dict[str, str]:
    """``{"episode_id": "session"}`` from repeated ``--column CANON=NAME``; McrlInputError for a malformed item."""
    mapping: dict[str, str] = {}
    for item in items:
        canonical, sep, name = (part.strip() for part in item.partition("="))
        if not sep or not canonical or not name:
            raise McrlInputError(f"--column {item!r} must be CANON=NAME, e.g. episode_id=session")
        if canonical in mapping:
            raise McrlInputError(f"--column {canonical} is given twice")
        mapping[canonical] = name
    return mapping


def chosen_estimators(listing: str | None, column_target: bool, ci: str) -> tuple[str, ...]:
    """The estimators of ``--estimators a,b,c`` (the default depends on the target and the interval)."""
    if listing is None:
        from mcrl.ope._names import BOUNDED_ESTIMATORS, DEFAULT_ESTIMATORS, LOGGED_ACTION_ESTIMATORS

        if ci in BOUND_METHODS:
            return tuple(name for name in DEFAULT_ESTIMATORS if name in BOUNDED_ESTIMATORS)
        return LOGGED_ACTION_ESTIMATORS if column_target else DEFAULT_ESTIMATORS
    names = tuple(name.strip() for name in listing.split(","))
    if not all(names):
        raise McrlInputError(f"--estimators {listing!r}: a comma-separated list such as ois,wis,pdis")
    return names


def split_estimators(chosen: Sequence[str]) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """``(those of mcrl.ope._intervals, the expected per-decision ones)`` of ``chosen``, each in the order asked;
    McrlInputError for an unknown name or a name listed twice."""
    from mcrl.ope._names import ESTIMATORS

    for name in chosen:
        if name not in ESTIMATORS and name not in EXPECTED_ESTIMATORS:
            raise McrlInputError(f"unknown estimator {name!r}; choose from "
                                 f"{', '.join((*ESTIMATORS, *EXPECTED_ESTIMATORS))}")
    if len(set(chosen)) != len(chosen):
        raise McrlInputError(f"estimator listed twice in {', '.join(chosen)}")
    return (tuple(n for n in chosen if n not in EXPECTED_ESTIMATORS),
            tuple(n for n in chosen if n in EXPECTED_ESTIMATORS))


def check_expected_options(listing: str | None, *, column_target: bool, stream: bool, scaled: bool,
                           compare_estimator: str, reward_model: str | None, clip: float | None,
                           truncate: float | None) -> tuple[str, ...]:
    """The expected per-decision estimators of ``--estimators`` (docs/ope-cli.md); McrlInputError naming the first
    option they cannot honour, before anything is read."""
    if compare_estimator in EXPECTED_ESTIMATORS:
        raise McrlInputError(f"--compare-estimator {compare_estimator} is not available: the paired comparison of two "
                             "targets has no expected per-decision form; use pdis or wpdis")
    names = tuple(n.strip() for n in (listing or "").split(",") if n.strip() in EXPECTED_ESTIMATORS)
    if not names:
        if reward_model is not None:
            raise McrlInputError(f"--reward-model applies to {' and '.join(EXPECTED_ESTIMATORS)}; add one to "
                                 "--estimators")
        return names
    what = " and ".join(names)
    needs, is_, does = ("need", "are", "do") if len(names) > 1 else ("needs", "is", "does")
    if column_target:
        raise McrlInputError(f"{what} {needs} the target's probabilities of every action in every state (--target P), "
                             "not only those of the logged actions (--target-column)")
    if stream:
        raise McrlInputError(f"{what} {is_} not available with --stream: the cross-fitted reward table and the paired "
                             "variance reduction need every episode in memory; drop --stream")
    if scaled:
        raise McrlInputError(f"{what} {is_} not available with --seeds or --executor: partitioned evaluation merges "
                             "sums over files, and the cross-fitted reward table needs every episode at once")
    if clip is not None or truncate is not None:
        raise McrlInputError(f"{what} {does} not clip or truncate the importance weights: drop --clip and --truncate, "
                             f"or evaluate {what} separately")
    return names


def expected_reward_env(reward_model: str | None, env):
    """The environment whose model gives ``rbar`` for ``--reward-model`` (None: fit the table on the logs)."""
    model = getattr(env, "model", None)
    if reward_model == "env" and model is None:
        name = "the logs record no environment" if env is None else f"{env.id} has no exact model"
        raise McrlInputError(f"--reward-model env needs an environment with an exact model, and {name}: use "
                             "--reward-model fitted (or auto)")
    if reward_model == "fitted" or model is None:
        return None
    return env


def parsed_return_range(text: str | None) -> tuple[float, float] | None:
    """``(low, high)`` of ``--return-range LOW,HIGH``."""
    if text is None:
        return None
    parts = text.split(",")
    try:
        low, high = (float(part) for part in parts)
    except ValueError:
        raise McrlInputError(f"--return-range {text!r} must be two numbers LOW,HIGH, e.g. -1,1") from None
    return low, high


def target_column_spec(column: str) -> dict[str, str]:
    """The loader's column target of ``--target-column``."""
    if column not in TARGET_COLUMNS:
        raise McrlInputError(f"--target-column is target_prob or target_logp, not {column!r} (for a column of "
                             f"another name add --column target_prob={column} or --column target_logp={column})")
    return {"column": column}


@dataclass(frozen=True)
class RecordedSpaces:
    """The state space and actions a log's metadata records, with its environment id and options (None if none):
    what a policy file is read over when the environment itself cannot be made."""

    state_space: StateSpace
    n_actions: int
    id: str | None
    options: dict[str, Any] | None = None


def recorded_spaces(logs: Path) -> RecordedSpaces | None:
    """The :class:`RecordedSpaces` of a Parquet log with ``mcrl`` metadata, else None."""
    from mcrl.logs._parquet import log_files, parquet_schemas, recorded_layout
    from mcrl.logs._sources import log_format

    if log_format(logs) != "parquet":
        return None
    files = log_files(logs)
    layout = recorded_layout(files, parquet_schemas(files))
    if layout.get("state_space") is None or layout.get("n_actions") is None:
        return None
    return RecordedSpaces(layout["state_space"], int(layout["n_actions"]), layout.get("env_id"),
                          layout.get("env_options"))


def comparison_record(comparison, name_a: str, name_b: str) -> dict[str, Any]:
    """``Comparison.to_dict()`` with each side's target named."""
    record = comparison.to_dict()
    record["a"]["target"], record["b"]["target"] = name_a, name_b
    return record


def expected_interval_note(estimator: str, ci: str, n_episodes: int, confidence_level: float) -> str:
    """What the normal interval of an expected per-decision estimate stands in for, given ``--ci``."""
    if ci not in ("t", "auto"):
        return (f"--ci {ci} is not implemented for {estimator}: this is its normal interval, from the standard error "
                "of its per-episode terms")
    from mcrl._core.stats import normal_quantile, t_quantile

    ratio = t_quantile(confidence_level, n_episodes - 1) / normal_quantile(confidence_level)
    return f"normal quantile z, not Student t's: with {n_episodes:,} episodes t_(n-1) / z = {ratio:.5f}"


def expected_record(result, *, requested: str, ci: str, seed: dict[str, Any] | None, n_truncated: int
                    ) -> dict[str, Any]:
    """The ``estimates`` entry of an :class:`~mcrl.ope._expected.ExpectedPerDecision`: the keys of the other
    estimates plus ``variance_reduction`` (against pdis, or wpdis for wepdis, paired on the same episodes),
    ``variance_reduction_whole_episode`` (against ois or wis) and ``reward_model``."""
    from mcrl.ope._estimators import clipping_report
    from mcrl.ope._intervals import SHARED_ASSUMPTION

    low, high = result.confidence_interval(result.confidence_level)
    assumptions = [f"{EXPECTED_COVERAGE}: {result.unbiased_by}", SHARED_ASSUMPTION]
    if n_truncated:
        assumptions.append(f"{n_truncated} episodes were cut by a step limit: they count as ending at the cut, so "
                           "this estimates the return up to the cut")
    assumptions.append(EXPECTED_INTERVAL)
    notes = [expected_interval_note(result.estimator, ci, result.n_episodes, result.confidence_level)]
    coverage = result.coverage
    if coverage.unseen_pairs:
        notes.append(f"{coverage.unseen_pairs:,} table entries the target can take were never seen by the fit half: "
                     f"{coverage.sampled_steps:,} steps keep their sampled per-decision term")
    per_decision, whole_episode = (vr.to_dict() for vr in result.variance_reduction)
    per_decision["interval_method"] = "delta method on log(se_baseline^2 / se^2), paired episode terms"
    no_clipping = clipping_report(None, None, np.empty((0, 4)), np.empty(0), 0)
    return json_ready({
        "estimator": result.estimator, "value": result.value, "standard_error": result.standard_error,
        "ci": [low, high], "ci_method": "normal", "confidence_level": result.confidence_level,
        "n_episodes": result.n_episodes, "gamma": result.gamma, "assumptions": assumptions, "notes": notes,
        "clipping": vars(no_clipping),
        "variance_reduction": per_decision, "variance_reduction_whole_episode": whole_episode,
        "reward_model": {"requested": requested, "source": "env" if result.reward_model == "model" else "fitted",
                         "detail": result.reward_model_detail if seed is None else (
                             "mean reward per (first step or later, state, action), 2-fold cross-fitted on halves "
                             f"drawn with SeedSequence({seed['entropy']}).spawn(3)[2]"),
                         "seed": seed, "coverage": vars(coverage),
                         "aliased_observations": result.aliased_observations},
    })


def expected_lines(estimates: dict[str, dict[str, Any]]) -> list[str]:
    """One line per expected per-decision estimate: its variance reduction and where its reward table came from."""
    lines = []
    for name, e in estimates.items():
        if name not in EXPECTED_ESTIMATORS:
            continue
        vr = e["variance_reduction"]
        factor = "undefined" if vr["factor"] is None else f"{vr['factor']:.3g}"
        interval = ""
        if vr["interval"] is not None:
            low, high = vr["interval"]
            interval = f" ({100 * e['confidence_level']:g}% interval {low:.3g} to {high:.3g})"
        lines.append(f"{name}: variance reduction against {vr['baseline']} {factor}{interval}, paired on the same "
                     f"episodes; reward model {e['reward_model']['source']}: {e['reward_model']['detail']}; "
                     f"{e['notes'][0]}")
    return lines


def evaluation_document(logs: Path, env, evaluation, timings: dict[str, float], settings: dict[str, Any], *,
                        estimates: dict[str, dict[str, Any]] | None = None, comparison=None,
                        compare: str | None = None) -> dict[str, Any]:
    """The JSON document of ``mcrl evaluate`` (schema in docs/ope-cli.md): the :class:`~mcrl.ope._evaluation.Evaluation`
    with the command's logs, environment, timings and settings. ``estimates`` replaces the evaluation's records when
    the command asked for estimators it does not hold (the expected per-decision ones), in the order asked;
    ``comparison`` is the :class:`~mcrl.ope._intervals.Comparison` with the target ``compare``."""
    document = {"logs": str(logs), "env": None if env is None else env.id, **evaluation.to_dict(), "timings": timings,
                "settings": settings}
    if estimates is not None:
        document["estimates"] = estimates
    if comparison is not None:
        document["comparison"] = comparison_record(comparison, evaluation.target_name, compare)
    return json_ready(document)


def scaled_evaluate(logs: Path, *, target: str | None, target_column: str | None, env_id: str | None,
                    env_option: list[str] | None, names: dict[str, str], estimators: str | None, ci,
                    confidence_level: float, gamma: float, clip: float | None, truncate: float | None,
                    return_range: str | None, resamples: int | None, seed: int, seeds: int, executor,
                    ray_address: str | None, json_output: bool, unsupported: Mapping[str, Any]) -> None:
    """``--seeds K``: the in-memory evaluation with each of the K child seeds
    (:func:`~mcrl.runs._multiseed.evaluate_seeds`); ``--executor`` alone: the partitions of a folder reduced on the
    executor (:func:`evaluate_partitioned`)."""
    from mcrl._core.executors import make_executor
    from mcrl.ope._partitioned import evaluate_partitioned

    for option, value in unsupported.items():
        if value:
            raise McrlInputError(f"{option} is not available with --seeds or --executor (docs/scaling.md)")
    if seeds == 1 and not Path(logs).is_dir():
        raise McrlInputError(f"--executor evaluates the files of a Parquet folder as partitions, and {logs} is one "
                             "file: evaluate it without --executor (--stream if it is larger than memory), or with "
                             "--seeds K to run K seeds on the executor")
    env, recorded = evaluation_env(logs, env_id, env_option, needed=target is not None)
    if target is not None:
        from mcrl.envs._policy_specs import policy_from_spec

        scored_by = policy_from_spec(target, policy_spaces(logs, env, recorded, target))
    else:
        scored_by = target_column_spec(target_column)
    ci_name = None if ci is None else str(ci.value if hasattr(ci, "value") else ci)
    if seeds == 1 and ci_name not in (None, "auto", "t"):
        raise McrlInputError(f"--executor evaluates the partitions apart from sums of fixed size: Student t "
                             f"intervals only, not --ci {ci_name} (use --ci t)")
    interval = (ci_name or "auto") if seeds > 1 else "t"
    check_interval_options(interval, f"--ci {interval}" if seeds > 1 else "--executor (Student t intervals only)",
                           chosen_estimators(estimators, target_column is not None, interval), None, resamples,
                           return_range)  # before an executor starts
    with make_executor(executor, ray_address) as runner:
        if seeds > 1:
            multiseed_evaluation(logs, scored_by, env, runner, names=names, estimators=estimators,
                                 column_target=target_column is not None, ci=ci_name or "auto",
                                 confidence_level=confidence_level, gamma=gamma, clip=clip, truncate=truncate,
                                 return_range=return_range, resamples=resamples, seed=seed,
                                 seeds=seeds, json_output=json_output)
            return
        chosen = chosen_estimators(estimators, target_column is not None, "t")
        if estimators is None:  # the defaults, less those this mode cannot do without a given Q
            left_out = [name for name in chosen if name in DOUBLY_ROBUST]
            chosen = tuple(name for name in chosen if name not in DOUBLY_ROBUST)
            if left_out:
                note(f"{' and '.join(left_out)} left out of the default estimators: their Q is cross-fitted over "
                     "positions in the whole log, which partitions evaluated apart do not have")
        asked = [name for name in chosen if name in DOUBLY_ROBUST]
        if asked:  # the library's advice, a Q table, is not an option of the command line with --executor
            raise McrlInputError(f"--estimators {','.join(asked)} with --executor: their Q is cross-fitted over "
                                 "positions in the whole log, which partitions evaluated apart do not have, and "
                                 "--q-model needs one process; leave them out, or evaluate the log without "
                                 "--executor (--stream for logs larger than memory)")
        check_evaluation_options(chosen, IntervalMethod.t, confidence_level, clip, truncate,
                                     target_column is not None, None)
        with spinner(f"evaluating the partitions of {logs} on {runner.name}"):
            result = evaluate_partitioned(logs, scored_by, chosen, executor=runner, columns=names or None, env=env,
                                          gamma=gamma, clip=clip, truncate=truncate, confidence_level=confidence_level)
    document = evaluation_document(logs, env, result, {}, {
        "estimators": list(chosen), "ci": "t", "confidence_level": confidence_level, "gamma": gamma, "clip": clip,
        "truncate": truncate, "n_resamples": None, "cross_fit_splits": None, "return_range": None, "seed": seed,
        "on_bad_episode": "error", "columns": names, "compare_estimator": None, "stream": False,
        "reward_model": None})  # the keys of the other modes; what partitions cannot do is None
    if json_output:
        emit_json(document)
    else:
        print_partitioned(document)
    warnings_on_stderr(document, json_output)


def print_partitioned(document: dict[str, Any]) -> None:
    console = rich_console()
    say(console, f"{document['target']} on {document['n_episodes']:,} episodes ({document['n_steps']:,} steps) in "
                 f"{len(document['partitions'])} partitions, reduced on {document['executor']} with "
                 f"{document['workers']} workers in {document['seconds']:.2f} s ({document['passes']} passes)")
    console.print(out.estimates_table(document["estimates"]))
    console.print(out.diagnostics_table(document["diagnostics"]))
    for item in document["warnings"]:
        console.print("[bold yellow]warning[/]: ", end="")
        say(console, item["message"])


def multiseed_evaluation(logs: Path, scored_by, env, runner, *, names, estimators, column_target: bool, ci: str,
                         confidence_level, gamma, clip, truncate, return_range, resamples, seed, seeds,
                         json_output) -> None:
    from mcrl.cli._seeds import evaluate_command
    from mcrl.ope._intervals import DEFAULT_RESAMPLES
    from mcrl.ope._loading import load_for_evaluation

    chosen = chosen_estimators(estimators, column_target, ci)
    check_evaluation_options(chosen, IntervalMethod(ci), confidence_level, clip, truncate, column_target, None)
    bounds = parsed_return_range(return_range)
    with spinner(f"reading {logs}"):
        loaded = load_for_evaluation(logs, scored_by, columns=names or None, env=env)
    header = {"logs": str(logs), "env": None if env is None else env.id, "target": loaded.data.target_name,
              "n_episodes": loaded.data.episodes.n_episodes, "n_steps": loaded.data.episodes.n_steps}
    evaluate_command(loaded.data, chosen, seeds=seeds, executor=runner, seed=seed, json_output=json_output,
                     header=header, confidence_level=confidence_level, ci=ci, gamma=gamma, clip=clip, truncate=truncate,
                     n_resamples=resamples or DEFAULT_RESAMPLES, return_range=bounds)
