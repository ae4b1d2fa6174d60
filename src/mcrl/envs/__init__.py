"""Environments: one contract (:class:`Environment`), mcrl's compiled built-ins, every finite Gymnasium env, and the
rollouts that turn an environment and a policy into an episode batch.

Blackjack, the racetrack, the compiled classic-control twins (CartPole, MountainCar, Acrobot) and Gymnasium itself
are imported on first use.
"""

from mcrl._core.lazy import exports_by_module, lazy_exports

_EXPORTS = exports_by_module(__name__, {
    "_base": ("DEFAULT_MAX_STEPS", "Environment"),
    "_tabular": ("TabularMDP",),
    "_registry": ("make", "list_environments", "parse_env_options"),
    "_infinite_variance": ("make_infinite_variance",),
    "_random_walk": ("make_random_walk",),
    "_random_walk_1000": ("make_random_walk_1000",),
    "_blackjack": ("make_blackjack", "blackjack_model", "blackjack_threshold_policy"),
    "_racetrack": ("make_racetrack", "racetrack_trajectory", "render_track"),
    "_drifting": ("make_drifting_bandit",),
    "_gymnasium": (
        "make_gymnasium_env", "model_from_p_table", "rollout_gymnasium", "GymnasiumEpisodeSource", "Episode",
    ),
    "_rollouts": ("simulate", "simulate_parallel"),
    "_policy_specs": ("policy_from_spec",),
    "_classic_control": ("COMPILED_ENVS", "TIME_LIMITS", "linear_softmax_rollout"),
})
__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
