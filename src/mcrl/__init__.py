"""mcrl: Monte Carlo reinforcement learning, from the textbook's chapter 5 to off-policy evaluation of logs.

The public API is re-exported here and loaded on first use, so ``import mcrl`` (and the CLI) start quickly.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__version__ = "0.1.0"

_EXPORTS = {
    # environments
    "make": "mcrl.envs._registry",
    "list_environments": "mcrl.envs._registry",
    "Environment": "mcrl.envs._base",
    "TabularMDP": "mcrl.envs._tabular",
    "StateSpace": "mcrl._spaces",
    "blackjack_threshold_policy": "mcrl.envs._blackjack",
    # episodes and logs
    "EpisodeBatch": "mcrl._episodes",
    "concatenate": "mcrl._episodes",
    "simulate": "mcrl._simulate",
    "read_episodes": "mcrl._logs",
    "write_episodes": "mcrl._logs",
    "discounted_returns": "mcrl._returns",
    "first_visit_mask": "mcrl._returns",
    # policies
    "TabularPolicy": "mcrl._policies",
    "uniform_policy": "mcrl._policies",
    "deterministic_policy": "mcrl._policies",
    "greedy_policy": "mcrl._policies",
    "epsilon_greedy_policy": "mcrl._policies",
    "load_policy": "mcrl._policy_files",
    "save_policy": "mcrl._policy_files",
    "policy_from_spec": "mcrl._policy_files",
    # prediction and control
    "predict": "mcrl._prediction",
    "predict_policy": "mcrl._prediction",
    "PredictionResult": "mcrl._prediction",
    "mc_exploring_starts": "mcrl._control",
    "mc_on_policy": "mcrl._control",
    "mc_off_policy": "mcrl._control",
    "ControlResult": "mcrl._control",
    "EpsilonSchedule": "mcrl._schedules",
    # drift and scale of rewards
    "run_adaptive_control": "mcrl._adaptive",
    "AdaptiveControlResult": "mcrl._adaptive",
    "plot_optimal_action_fraction": "mcrl._adaptive",
    "make_drifting_bandit": "mcrl.envs._drifting",
    # exact answers
    "evaluate_policy": "mcrl._exact",
    "solve_optimal": "mcrl._exact",
    "ExactSolution": "mcrl._exact",
    "expected_visits": "mcrl._exact",
    # off-policy evaluation
    "OffPolicyBatch": "mcrl.ope._data",
    "load_for_evaluation": "mcrl.ope._loading",
    "evaluate_estimators": "mcrl.ope._intervals",
    "compare_targets": "mcrl.ope._intervals",
    "Estimate": "mcrl.ope._intervals",
    "Comparison": "mcrl.ope._intervals",
    "diagnose": "mcrl.ope._diagnostics",
    "Diagnostics": "mcrl.ope._diagnostics",
    "write_report": "mcrl.ope._report",
    "evaluate_log": "mcrl.ope._streaming",
    "evaluate_stream": "mcrl.ope._streaming",
    "stream_statistics": "mcrl.ope._streaming",
    "LogEvaluation": "mcrl.ope._streaming",
    "StreamStatistics": "mcrl.ope._streaming",
    # convergence diagnostics
    "geweke_z": "mcrl._convergence",
    "batch_means_standard_error": "mcrl._convergence",
    "effective_sample_size": "mcrl._convergence",
    "monte_carlo_standard_error": "mcrl._convergence",
    "return_variance_over_time": "mcrl._convergence",
    "return_variance_trend": "mcrl._convergence",
    "variance_from_moments": "mcrl._convergence",
    "ReturnVarianceTrend": "mcrl._convergence",
    "state_action_coverage": "mcrl._convergence",
    "episode_length_summary": "mcrl._convergence",
    "convergence_report": "mcrl._convergence",
    "control_diagnostics": "mcrl._convergence",
    "prediction_diagnostics": "mcrl._convergence",
    "ConvergenceReport": "mcrl._convergence",
    # variance reduction
    "predict_variance_reduced": "mcrl.variance._prediction",
    "VarianceReducedPrediction": "mcrl.variance._prediction",
    "compare_policies": "mcrl.variance._crn",
    "PolicyComparison": "mcrl.variance._crn",
    "expected_per_decision": "mcrl.ope._expected",
    "ExpectedPerDecision": "mcrl.ope._expected",
    # scaling out: executors, multi-seed runs, partitioned evaluation
    "LocalExecutor": "mcrl._executors",
    "RayExecutor": "mcrl._executors",
    "simulate_parallel": "mcrl._executors",
    "run_seeds": "mcrl._multiseed",
    "predict_seeds": "mcrl._multiseed",
    "control_seeds": "mcrl._multiseed",
    "evaluate_seeds": "mcrl._multiseed",
    "MultiSeedResult": "mcrl._multiseed",
    "evaluate_partitioned": "mcrl.ope._partitioned",
    "PartitionedEvaluation": "mcrl.ope._partitioned",
    # run records and checkpoints
    "resume_control": "mcrl._run_records",
    "write_run_figures": "mcrl._run_records",
    "CheckpointError": "mcrl._checkpoints",
    # randomness and errors
    "spawn_streams": "mcrl._rng",
    "McrlInputError": "mcrl._errors",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'mcrl' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__


if TYPE_CHECKING:  # pragma: no cover
    from mcrl._adaptive import AdaptiveControlResult, plot_optimal_action_fraction, run_adaptive_control  # noqa: F401
    from mcrl._checkpoints import CheckpointError  # noqa: F401
    from mcrl._control import ControlResult, mc_exploring_starts, mc_off_policy, mc_on_policy  # noqa: F401
    from mcrl._convergence import (  # noqa: F401
        ConvergenceReport,
        ReturnVarianceTrend,
        batch_means_standard_error,
        control_diagnostics,
        convergence_report,
        effective_sample_size,
        episode_length_summary,
        geweke_z,
        monte_carlo_standard_error,
        prediction_diagnostics,
        return_variance_over_time,
        return_variance_trend,
        state_action_coverage,
        variance_from_moments,
    )
    from mcrl._episodes import EpisodeBatch, concatenate  # noqa: F401
    from mcrl._errors import McrlInputError  # noqa: F401
    from mcrl._exact import ExactSolution, evaluate_policy, expected_visits, solve_optimal  # noqa: F401
    from mcrl._executors import LocalExecutor, RayExecutor, simulate_parallel  # noqa: F401
    from mcrl._logs import read_episodes, write_episodes  # noqa: F401
    from mcrl._multiseed import (  # noqa: F401
        MultiSeedResult,
        control_seeds,
        evaluate_seeds,
        predict_seeds,
        run_seeds,
    )
    from mcrl._policies import (  # noqa: F401
        TabularPolicy,
        deterministic_policy,
        epsilon_greedy_policy,
        greedy_policy,
        uniform_policy,
    )
    from mcrl._policy_files import load_policy, policy_from_spec, save_policy  # noqa: F401
    from mcrl._prediction import PredictionResult, predict, predict_policy  # noqa: F401
    from mcrl._returns import discounted_returns, first_visit_mask  # noqa: F401
    from mcrl._rng import spawn_streams  # noqa: F401
    from mcrl._run_records import resume_control, write_run_figures  # noqa: F401
    from mcrl._schedules import EpsilonSchedule  # noqa: F401
    from mcrl._simulate import simulate  # noqa: F401
    from mcrl._spaces import StateSpace  # noqa: F401
    from mcrl.envs._base import Environment  # noqa: F401
    from mcrl.envs._blackjack import blackjack_threshold_policy  # noqa: F401
    from mcrl.envs._drifting import make_drifting_bandit  # noqa: F401
    from mcrl.envs._registry import list_environments, make  # noqa: F401
    from mcrl.envs._tabular import TabularMDP  # noqa: F401
    from mcrl.ope._data import OffPolicyBatch  # noqa: F401
    from mcrl.ope._diagnostics import Diagnostics, diagnose  # noqa: F401
    from mcrl.ope._expected import ExpectedPerDecision, expected_per_decision  # noqa: F401
    from mcrl.ope._intervals import Comparison, Estimate, compare_targets, evaluate_estimators  # noqa: F401
    from mcrl.ope._loading import load_for_evaluation  # noqa: F401
    from mcrl.ope._partitioned import PartitionedEvaluation, evaluate_partitioned  # noqa: F401
    from mcrl.ope._report import write_report  # noqa: F401
    from mcrl.ope._streaming import (  # noqa: F401
        LogEvaluation,
        StreamStatistics,
        evaluate_log,
        evaluate_stream,
        stream_statistics,
    )
    from mcrl.variance._crn import PolicyComparison, compare_policies  # noqa: F401
    from mcrl.variance._prediction import VarianceReducedPrediction, predict_variance_reduced  # noqa: F401
