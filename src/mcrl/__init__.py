"""mcrl: Monte Carlo reinforcement learning, from the textbook's chapter 5 to off-policy evaluation of logs.

The public API is re-exported here and loaded on first use, so ``import mcrl`` (and the CLI) start quickly. Each name
is listed once, here, with the subpackage that exports it; the subpackage's own ``_EXPORTS`` says which of its modules
defines it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from mcrl._core.lazy import defining_modules, lazy_exports
from mcrl._core.version import __version__  # noqa: F401 (mcrl.__version__)

_PUBLIC = {
    # environments
    "make": "mcrl.envs",
    "list_environments": "mcrl.envs",
    "Environment": "mcrl.envs",
    "TabularMDP": "mcrl.envs",
    "StateSpace": "mcrl._core.spaces",
    "blackjack_threshold_policy": "mcrl.envs",
    # episodes and logs
    "EpisodeBatch": "mcrl.episodes",
    "concatenate": "mcrl.episodes",
    "simulate": "mcrl.envs",
    "read_episodes": "mcrl.logs",
    "write_episodes": "mcrl.logs",
    "write_observation_log": "mcrl.logs",
    "discounted_returns": "mcrl.episodes",
    "first_visit_mask": "mcrl.episodes",
    # policies
    "TabularPolicy": "mcrl.policies",
    "uniform_policy": "mcrl.policies",
    "deterministic_policy": "mcrl.policies",
    "greedy_policy": "mcrl.policies",
    "epsilon_greedy_policy": "mcrl.policies",
    "load_policy": "mcrl.policies",
    "save_policy": "mcrl.policies",
    "load_function": "mcrl.policies",
    "ObservationFunction": "mcrl.policies",
    "policy_from_spec": "mcrl.envs",
    # prediction and control
    "predict": "mcrl.prediction",
    "predict_policy": "mcrl.prediction",
    "PredictionResult": "mcrl.prediction",
    "evaluate_agent": "mcrl.prediction",
    "AgentEvaluation": "mcrl.prediction",
    "audit_critic": "mcrl.prediction",
    "CriticAudit": "mcrl.prediction",
    # function approximation (chapter 9)
    "parse_features": "mcrl.features",
    "predict_approximate": "mcrl.prediction",
    "gradient_mc": "mcrl.prediction",
    "least_squares_mc": "mcrl.prediction",
    "semi_gradient_td": "mcrl.prediction",
    "ApproximatePrediction": "mcrl.prediction",
    "predict_agent_approximate": "mcrl.prediction",
    "AgentApproximation": "mcrl.prediction",
    "mc_exploring_starts": "mcrl.runs",
    "mc_on_policy": "mcrl.runs",
    "mc_off_policy": "mcrl.runs",
    "ControlResult": "mcrl.control",
    "EpsilonSchedule": "mcrl.control",
    # drift and scale of rewards
    "run_adaptive_control": "mcrl.control",
    "AdaptiveControlResult": "mcrl.control",
    "plot_optimal_action_fraction": "mcrl.plots",
    "make_drifting_bandit": "mcrl.envs",
    # exact answers
    "evaluate_policy": "mcrl.exact",
    "solve_optimal": "mcrl.exact",
    "ExactSolution": "mcrl.exact",
    "expected_visits": "mcrl.exact",
    "value_projection": "mcrl.exact",
    "td_fixed_point": "mcrl.exact",
    # off-policy evaluation
    "OffPolicyBatch": "mcrl.ope",
    "load_for_evaluation": "mcrl.ope",
    "evaluate_estimators": "mcrl.ope",
    "compare_targets": "mcrl.ope",
    "Estimate": "mcrl.ope",
    "Comparison": "mcrl.ope",
    "diagnose": "mcrl.ope",
    "Diagnostics": "mcrl.ope",
    "write_report": "mcrl.plots",
    "evaluate_log": "mcrl.ope",
    "evaluate_stream": "mcrl.ope",
    "stream_statistics": "mcrl.ope",
    "Evaluation": "mcrl.ope",
    "LogEvaluation": "mcrl.ope",
    "StreamStatistics": "mcrl.ope",
    # convergence diagnostics
    "geweke_z": "mcrl.diagnostics",
    "batch_means_standard_error": "mcrl.diagnostics",
    "effective_sample_size": "mcrl.diagnostics",
    "monte_carlo_standard_error": "mcrl.diagnostics",
    "return_variance_over_time": "mcrl.diagnostics",
    "return_variance_trend": "mcrl.diagnostics",
    "variance_from_moments": "mcrl.diagnostics",
    "ReturnVarianceTrend": "mcrl.diagnostics",
    "state_action_coverage": "mcrl.diagnostics",
    "episode_length_summary": "mcrl.diagnostics",
    "convergence_report": "mcrl.diagnostics",
    "control_diagnostics": "mcrl.diagnostics",
    "prediction_diagnostics": "mcrl.diagnostics",
    "ConvergenceReport": "mcrl.diagnostics",
    # variance reduction
    "predict_variance_reduced": "mcrl.variance",
    "VarianceReducedPrediction": "mcrl.variance",
    "compare_policies": "mcrl.variance",
    "PolicyComparison": "mcrl.variance",
    "expected_per_decision": "mcrl.ope",
    "ExpectedPerDecision": "mcrl.ope",
    # scaling out: executors, multi-seed runs, partitioned evaluation
    "LocalExecutor": "mcrl._core.executors",
    "RayExecutor": "mcrl._core.executors",
    "simulate_parallel": "mcrl.envs",
    "run_seeds": "mcrl.runs",
    "predict_seeds": "mcrl.runs",
    "control_seeds": "mcrl.runs",
    "evaluate_seeds": "mcrl.runs",
    "MultiSeedResult": "mcrl.runs",
    "evaluate_partitioned": "mcrl.ope",
    "PartitionedEvaluation": "mcrl.ope",
    # run records and checkpoints
    "resume_control": "mcrl.runs",
    "write_run_figures": "mcrl.runs",
    "run_diagnostics": "mcrl.runs",
    "CheckpointError": "mcrl.runs",
    # randomness and errors
    "spawn_streams": "mcrl._core.rng",
    "McrlInputError": "mcrl._core.errors",
}

_EXPORTS = defining_modules(_PUBLIC)
__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)


if TYPE_CHECKING:  # pragma: no cover
    from mcrl._core.errors import McrlInputError  # noqa: F401
    from mcrl._core.executors import LocalExecutor, RayExecutor  # noqa: F401
    from mcrl._core.rng import spawn_streams  # noqa: F401
    from mcrl._core.spaces import StateSpace  # noqa: F401
    from mcrl.control import AdaptiveControlResult, ControlResult, EpsilonSchedule, run_adaptive_control  # noqa: F401
    from mcrl.diagnostics import (  # noqa: F401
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
    from mcrl.envs import (  # noqa: F401
        Environment,
        TabularMDP,
        blackjack_threshold_policy,
        list_environments,
        make,
        make_drifting_bandit,
        policy_from_spec,
        simulate,
        simulate_parallel,
    )
    from mcrl.episodes import EpisodeBatch, concatenate, discounted_returns, first_visit_mask  # noqa: F401
    from mcrl.exact import (  # noqa: F401
        ExactSolution,
        evaluate_policy,
        expected_visits,
        solve_optimal,
        td_fixed_point,
        value_projection,
    )
    from mcrl.features import parse_features  # noqa: F401
    from mcrl.logs import read_episodes, write_episodes, write_observation_log  # noqa: F401
    from mcrl.ope import (  # noqa: F401
        Comparison,
        Diagnostics,
        Estimate,
        Evaluation,
        ExpectedPerDecision,
        LogEvaluation,
        OffPolicyBatch,
        PartitionedEvaluation,
        StreamStatistics,
        compare_targets,
        diagnose,
        evaluate_estimators,
        evaluate_log,
        evaluate_partitioned,
        evaluate_stream,
        expected_per_decision,
        load_for_evaluation,
        stream_statistics,
    )
    from mcrl.plots import plot_optimal_action_fraction, write_report  # noqa: F401
    from mcrl.policies import (  # noqa: F401
        ObservationFunction,
        TabularPolicy,
        deterministic_policy,
        epsilon_greedy_policy,
        greedy_policy,
        load_function,
        load_policy,
        save_policy,
        uniform_policy,
    )
    from mcrl.prediction import (  # noqa: F401
        AgentApproximation,
        AgentEvaluation,
        ApproximatePrediction,
        CriticAudit,
        PredictionResult,
        audit_critic,
        evaluate_agent,
        gradient_mc,
        least_squares_mc,
        predict,
        predict_agent_approximate,
        predict_approximate,
        predict_policy,
        semi_gradient_td,
    )
    from mcrl.runs import (  # noqa: F401
        CheckpointError,
        MultiSeedResult,
        control_seeds,
        evaluate_seeds,
        mc_exploring_starts,
        mc_off_policy,
        mc_on_policy,
        predict_seeds,
        resume_control,
        run_diagnostics,
        run_seeds,
        write_run_figures,
    )
    from mcrl.variance import PolicyComparison, VarianceReducedPrediction, compare_policies, predict_variance_reduced  # noqa: F401
