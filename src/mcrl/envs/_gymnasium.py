"""The generic Gymnasium path: any Gymnasium env with finite observations and Discrete actions.

:func:`make_gymnasium_env` inspects the env's spaces and step limit. When the env is a toy-text env that publishes
its transition table ``P[s][a] = [(p, s', r, terminated), ...]`` and its ``initial_state_distrib`` (FrozenLake,
CliffWalking, Taxi), the table is compiled into a :class:`~mcrl.envs.TabularMDP`: an exact model for
:mod:`mcrl.exact` and a compiled simulator with the same return distribution as the Gymnasium env, truncation at
the TimeLimit included. Every other env runs through the real Gymnasium ``step``:

* :func:`rollout_gymnasium` generates a batch of episodes of a fixed :class:`~mcrl.TabularPolicy`
  (``simulate(..., backend="gymnasium")``);
* :class:`GymnasiumEpisodeSource` runs one episode at a time with an action-probability table that may change
  between episodes (control algorithms), optionally from an exploring start.

Both loops are lean: the policy's behaviour in each observation is looked up once per visited observation
(:class:`ActionRows`) and actions are drawn by inverse CDF from one uniform per stochastic step.
"""

from __future__ import annotations

import difflib
import functools
import itertools
import re
import warnings
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from mcrl._core.errors import McrlInputError
from mcrl._core.rng import Stream
from mcrl._core.spaces import StateSpace
from mcrl.envs._base import DEFAULT_MAX_STEPS, Environment
from mcrl.envs._tabular import TabularMDP
from mcrl.episodes._batch import EpisodeBatch
from mcrl.policies._tabular import TabularPolicy

ACTION_NAMES = {
    "gymnasium.envs.toy_text.frozen_lake.FrozenLakeEnv": ("left", "down", "right", "up"),
    "gymnasium.envs.toy_text.cliffwalking.CliffWalkingEnv": ("up", "right", "down", "left"),
    "gymnasium.envs.toy_text.taxi.TaxiEnv": ("south", "north", "east", "west", "pickup", "dropoff"),
    "gymnasium.envs.toy_text.blackjack.BlackjackEnv": ("stick", "hit"),
}
"""Action labels of the toy-text envs, from their docstrings; other envs get ``"0", "1", ...``."""

UNIFORM_BLOCK = 4096
"""Uniforms drawn from the policy generator at a time (the sequence does not depend on it)."""


# ---------------------------------------------------------------------------------------------------------------
# Making the environment


def make_gymnasium_env(env_id: str, **options) -> Environment:
    """An :class:`Environment` for the Gymnasium env ``env_id`` made with ``gymnasium.make(env_id, **options)``.

    The observation space must be ``Discrete`` or a ``Tuple`` of ``Discrete`` and the action space ``Discrete``.
    ``max_steps`` is the TimeLimit's ``max_episode_steps`` (``options`` may override it, as in
    ``gymnasium.make``), or ``DEFAULT_MAX_STEPS`` when the env has no TimeLimit. If the env publishes a ``P``
    table (see :func:`model_from_p_table`), the result also has ``model`` and a compiled simulator.

    Raises:
        McrlInputError: unknown id, an option ``gymnasium.make`` rejects, or unsupported spaces.
    """
    gym_env = gymnasium_make(env_id, options)
    try:
        state_space = StateSpace.from_gymnasium(gym_env.observation_space, env_id)
        n_actions = discrete_action_count(gym_env.action_space, env_id)
        max_steps = time_limit_steps(gym_env) or DEFAULT_MAX_STEPS
        model = model_from_p_table(gym_env.unwrapped) if has_only_bookkeeping_wrappers(gym_env) else None
        names = ACTION_NAMES.get(qualified_name(gym_env.unwrapped), ())
    finally:
        gym_env.close()
    return Environment(
        id=env_id,
        options=dict(options),
        state_space=state_space,
        n_actions=n_actions,
        max_steps=max_steps,
        kernel_params=None if model is None else model.kernel_params(),
        model=model,
        gymnasium_factory=functools.partial(gymnasium_make, env_id, dict(options)),
        action_names=names if len(names) == n_actions else tuple(str(a) for a in range(n_actions)),
    )


def gymnasium_make(env_id: str, options: dict[str, Any]):
    """``gymnasium.make(env_id, **options)`` with its errors turned into one-line McrlInputErrors."""
    import gymnasium
    from gymnasium import error

    for key, default in (boolean_option_defaults(env_id) if options else {}).items():
        if key in options and not isinstance(options[key], bool):
            raise McrlInputError(f"{env_id}: option {key} must be true or false (default {str(default).lower()}), "
                                 f"got {options[key]!r}")
    try:
        return gymnasium.make(env_id, **options)
    except (error.UnregisteredEnv, error.DeprecatedEnv) as exc:
        raise McrlInputError(unknown_environment_message(env_id, one_line(exc))) from None
    except error.Error as exc:
        raise McrlInputError(f"{env_id}: {one_line(exc)}") from None
    except ImportError as exc:  # the env's own dependency (jax for tabular/Blackjack-v0, pygame, mujoco, ...)
        missing = f"the module {exc.name!r}" if getattr(exc, "name", None) else "a module"
        raise McrlInputError(f"{env_id}: Gymnasium cannot make it here: it needs {missing}, which is not installed "
                             f"({one_line(exc)})") from None
    except (TypeError, ValueError, KeyError, AssertionError) as exc:
        if not options:
            raise
        raise McrlInputError(rejected_options_message(env_id, options, exc)) from None


def boolean_option_defaults(env_id: str) -> dict[str, bool]:
    """``{option: default}`` of the env's options whose default is a bool (``is_slippery``, ``sab``), from its
    registration and its constructor: ``gymnasium.make`` passes any value on and the env reads its truth, so
    ``is_slippery=5`` would be a slippery lake without a word. Empty for an id Gymnasium does not know."""
    import inspect

    import gymnasium
    from gymnasium.envs.registration import load_env_creator

    try:
        spec = gymnasium.spec(env_id)
        creator = load_env_creator(spec.entry_point) if isinstance(spec.entry_point, str) else spec.entry_point
        parameters = inspect.signature(creator).parameters.values()
    except (gymnasium.error.Error, ImportError, AttributeError, TypeError, ValueError):
        return {}  # an unknown id or entry point: gymnasium.make says what is wrong
    defaults = {p.name: p.default for p in parameters if p.default is not inspect.Parameter.empty}
    defaults.update(spec.kwargs)
    return {key: value for key, value in defaults.items() if isinstance(value, bool)}


def unknown_environment_message(env_id: str, detail: str = "") -> str:
    """``unknown environment 'X'`` with Gymnasium's explanation and the closest known ids."""
    import gymnasium

    from mcrl.envs._builtins import builtin_ids

    known = sorted(set(gymnasium.registry) | set(builtin_ids()))
    close = difflib.get_close_matches(env_id, known, n=3, cutoff=0.6)
    message = f"unknown environment {env_id!r}"
    if detail:
        message += f" ({detail})"
    if close:
        message += f"; close matches: {', '.join(close)}"
    return message


def rejected_options_message(env_id: str, options: dict[str, Any], exc: Exception) -> str:
    """Name the option ``gymnasium.make`` rejected (all of them when the error does not say which)."""
    text = clipped(one_line(exc))
    unexpected = re.search(r"unexpected keyword argument '([^']+)'", text)
    if unexpected:
        return f"{env_id}: unknown option {unexpected.group(1)!r}"
    named = [key for key in options if key in text] or list(options)
    shown = ", ".join(f"{key}={clipped(repr(options[key]))}" for key in named)
    return f"{env_id}: gymnasium.make rejected option {shown}: {type(exc).__name__}: {text}"


def clipped(text: str, limit: int = 200) -> str:
    """``text``, or its first ``limit`` characters and how many more there were (a message stays one line)."""
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text) - limit:,} more characters)"


def one_line(exc: Exception) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


def discrete_action_count(space, env_id: str) -> int:
    """The number of actions of a ``Discrete`` action space; McrlInputError for any other space."""
    from gymnasium import spaces

    if not isinstance(space, spaces.Discrete):
        raise McrlInputError(f"{env_id}: action space {space} is not supported; mcrl needs a Discrete action space")
    return int(space.n)


def time_limit_steps(gym_env) -> int | None:
    """The ``max_episode_steps`` of the env's TimeLimit wrapper, or None if it has none."""
    import gymnasium
    from gymnasium.wrappers import TimeLimit

    layer = gym_env
    while isinstance(layer, gymnasium.Wrapper):
        if isinstance(layer, TimeLimit):
            return int(layer._max_episode_steps)
        layer = layer.env
    return None


def has_only_bookkeeping_wrappers(gym_env) -> bool:
    """Whether every wrapper around the env leaves its dynamics alone (TimeLimit, OrderEnforcing, env checker).

    Only then is the unwrapped env's ``P`` table (plus the TimeLimit) a faithful model of what ``step`` does.
    """
    import gymnasium
    from gymnasium.wrappers import OrderEnforcing, PassiveEnvChecker, TimeLimit

    layer = gym_env
    while isinstance(layer, gymnasium.Wrapper):
        if type(layer) not in (TimeLimit, OrderEnforcing, PassiveEnvChecker):
            return False
        layer = layer.env
    return True


def qualified_name(obj) -> str:
    return f"{type(obj).__module__}.{type(obj).__qualname__}"


def model_from_p_table(unwrapped) -> TabularMDP | None:
    """The exact model of a toy-text env from its ``P`` table and ``initial_state_distrib``, or None.

    Gymnasium's toy-text ``step`` samples ``(p, s', r, terminated)`` from ``P[s][a]`` by inverse CDF and ``reset``
    samples from ``initial_state_distrib``, so the table is the dynamics exactly: FrozenLake's holes and goal are
    terminating outcomes; CliffWalking's cliff is a non-terminating outcome with reward -100 back to the start
    state; Taxi's illegal pickup/dropoff is reward -10 and a successful dropoff reward +20, terminating. The
    TimeLimit is not in the table; the Environment's ``max_steps`` applies it.

    Returns None when the env has no such table, when its spaces are not both ``Discrete``, or when it has
    dynamics outside the table (Taxi's ``fickle_passenger`` changes the destination from a hidden flag). A
    malformed table gives a warning and None.
    """
    from gymnasium import spaces

    p_table = getattr(unwrapped, "P", None)
    initial = getattr(unwrapped, "initial_state_distrib", None)
    obs_space, action_space = unwrapped.observation_space, unwrapped.action_space
    if not isinstance(p_table, dict) or initial is None or getattr(unwrapped, "fickle_passenger", False):
        return None
    if not (isinstance(obs_space, spaces.Discrete) and isinstance(action_space, spaces.Discrete)):
        return None
    n, s0 = int(obs_space.n), int(obs_space.start)
    n_actions, a0 = int(action_space.n), int(action_space.start)
    try:
        outcomes = [
            [[outcome_of(entry, s0, n) for entry in p_table[s + s0][a + a0]] for a in range(n_actions)]
            for s in range(n)
        ]
        initial_probs = np.asarray(initial, dtype=np.float64).reshape(n)
        return TabularMDP.from_outcomes(outcomes, initial_probs)
    except (KeyError, IndexError, TypeError, ValueError) as exc:
        warnings.warn(f"{qualified_name(unwrapped)}: P table not usable as a model ({one_line(exc)})", stacklevel=2)
        return None


def outcome_of(entry, s0: int, n: int) -> tuple[float, int, float, bool]:
    """One ``(p, s', r, terminated)`` entry of a ``P`` table with ``s'`` as a model index ``s' - start``."""
    p, s_next, r, terminated = entry
    index = int(s_next) - s0
    if not 0 <= index < n:
        raise ValueError(f"next state {s_next} outside the observation space")
    return float(p), index, float(r), bool(terminated)


# ---------------------------------------------------------------------------------------------------------------
# Running episodes on the real env


class ActionRows(dict):
    """``rows[obs]``: what the policy does in observation ``obs``, computed on the first visit.

    The value is an ``int`` action when the row is one-hot (no random draw needed) and otherwise the row's
    cumulative probabilities as a list (inverse-CDF sampling). Filling lazily makes a new table cost only the
    observations an episode visits.

    Args:
        probs: float64 ``[n_states, n_actions]``, ``probs[s, a] = pi(a | s)``.
        state_space: maps observations to rows.
        defined: bool ``[n_states]`` or None (all defined); visiting an undefined state raises McrlInputError.
        name: the policy's name for error messages.
    """

    def __init__(self, probs: np.ndarray, state_space: StateSpace, defined: np.ndarray | None = None,
                 name: str = "policy") -> None:
        super().__init__()
        self.probs = probs
        self.state_space = state_space
        self.defined = defined
        self.name = name

    def __missing__(self, obs):
        s = self.state_space.index(obs)
        if self.defined is not None and not self.defined[s]:
            raise McrlInputError(f"policy {self.name} does not define state {self.state_space.to_json(s)}")
        row = self.probs[s]
        a = int(np.argmax(row))
        if row[a] == 1.0:
            value = a
        else:
            cum = np.cumsum(row)
            cum[-1] = 1.0
            value = cum.tolist()
        self[obs] = value
        return value


def uniform_source(gen: np.random.Generator) -> Callable[[], float]:
    """A function returning the next ``U(0, 1)`` draw of ``gen`` (drawn ``UNIFORM_BLOCK`` at a time)."""
    blocks = iter(lambda: gen.random(UNIFORM_BLOCK).tolist(), None)
    return itertools.chain.from_iterable(blocks).__next__


class _Runner:
    """One real Gymnasium env, seeded once, and the columns of the steps it has run."""

    def __init__(self, env: Environment, stream: Stream) -> None:
        if env.gymnasium_factory is None:
            raise McrlInputError(f"{env.id} is built into mcrl and has no Gymnasium version; use --backend compiled")
        self.env = env
        self.gym_env = env.gymnasium_factory()
        a0 = int(getattr(self.gym_env.action_space, "start", 0))
        self.step = self.gym_env.step if a0 == 0 else (lambda a: self.gym_env.step(a + a0))
        self.next_u = uniform_source(stream.policy)
        self.seed: int | None = int(stream.env.integers(2**63))
        self.obs: list = []
        self.action: list[int] = []
        self.reward: list = []

    def reset(self):
        """Start an episode; the first reset seeds the env from the stream, later ones continue its generator."""
        obs, _ = self.gym_env.reset(seed=self.seed)
        self.seed = None
        return obs

    def run(self, rows: ActionRows, obs, max_steps: int, first_action: int = -1) -> tuple[int, bool]:
        """Run one episode from observation ``obs`` until it ends or ``max_steps`` steps; append its steps.

        ``first_action >= 0`` forces ``A_0`` (exploring starts). Returns ``(n_steps, terminated)``; an episode
        that did not terminate was truncated (by the env's TimeLimit or by ``max_steps``).
        """
        step, next_u = self.step, self.next_u
        obs_append, action_append, reward_append = self.obs.append, self.action.append, self.reward.append
        t0 = 0
        if first_action >= 0:
            obs_append(obs)
            action_append(first_action)
            obs, r, terminated, truncated, _ = step(first_action)
            reward_append(r)
            if terminated or truncated or max_steps == 1:
                return 1, bool(terminated)
            t0 = 1
        for t in range(t0, max_steps):
            x = rows[obs]
            if type(x) is int:
                a = x
            else:
                u = next_u()
                a = 0
                while u >= x[a]:
                    a += 1
            obs_append(obs)
            action_append(a)
            obs, r, terminated, truncated, _ = step(a)
            reward_append(r)
            if terminated or truncated:
                return t + 1, bool(terminated)
        return max_steps, False

    def columns(self, lengths: list[int], ended_terminated: list[bool]):
        """``(offsets, state, action, reward, terminated, truncated)`` of the steps run so far; clears them."""
        offsets = np.zeros(len(lengths) + 1, dtype=np.int64)
        np.cumsum(lengths, out=offsets[1:])
        state = observation_indices(self.env.state_space, self.obs)
        action = np.asarray(self.action, dtype=np.int64)
        reward = np.asarray(self.reward, dtype=np.float64)
        terminated = np.zeros(len(state), dtype=np.bool_)
        truncated = np.zeros(len(state), dtype=np.bool_)
        ended = np.asarray(ended_terminated, dtype=np.bool_)
        terminated[offsets[1:] - 1] = ended
        truncated[offsets[1:] - 1] = ~ended
        self.obs, self.action, self.reward = [], [], []
        return offsets, state, action, reward, terminated, truncated

    def close(self) -> None:
        self.gym_env.close()


def observation_indices(state_space: StateSpace, observations: list) -> np.ndarray:
    """int64 ``[n]``: the flat indices of a list of Gymnasium observations (ints or tuples of ints)."""
    if not observations:
        return np.zeros(0, dtype=np.int64)
    values = np.asarray(observations, dtype=np.int64)
    columns = list(values.T) if state_space.is_tuple else [values]
    return state_space.indices(columns)


def rollout_gymnasium(env: Environment, policy: TabularPolicy, n_episodes: int, stream: Stream,
                      max_steps: int) -> EpisodeBatch:
    """``n_episodes`` episodes of ``policy`` on the real Gymnasium env (``simulate(..., backend="gymnasium")``).

    The env is made once and seeded once from ``stream.env``; actions come from ``stream.policy``. An episode
    ends when the env terminates it, when the env truncates it (its TimeLimit), or after ``max_steps`` steps;
    the last two are flagged truncated. ``behavior_logp`` is ``log pi(A_t | S_t)``.

    Raises:
        McrlInputError: the env has no Gymnasium version, or an episode reaches a state the policy does not define.
    """
    runner = _Runner(env, stream)
    try:
        rows = ActionRows(policy.probs, env.state_space, policy.defined, policy.name)
        lengths, ended = [], []
        for _ in range(n_episodes):
            n_steps, terminated = runner.run(rows, runner.reset(), max_steps)
            lengths.append(n_steps)
            ended.append(terminated)
        offsets, state, action, reward, terminated, truncated = runner.columns(lengths, ended)
    finally:
        runner.close()
    return EpisodeBatch(offsets, state, action, reward, terminated, truncated, policy.log_prob(state, action),
                        env.state_space, env.n_actions)


class Episode(NamedTuple):
    """One episode's columns, as :class:`~mcrl.EpisodeBatch` holds them (``T`` steps)."""

    states: np.ndarray
    """int64 ``[T]``: the flat index of ``S_t``."""
    actions: np.ndarray
    """int64 ``[T]``: ``A_t``."""
    rewards: np.ndarray
    """float64 ``[T]``: ``R_{t+1}``."""
    terminated: np.ndarray
    """bool ``[T]``: True only on the last step of an episode that reached a terminal state."""
    truncated: np.ndarray
    """bool ``[T]``: True only on the last step of an episode that was cut off."""


class GymnasiumEpisodeSource:
    """Episodes one at a time from a real Gymnasium env, for control algorithms on the generic path.

    Each call of :meth:`episode` takes the current action probabilities, so an algorithm can improve its policy
    between episodes. The env is made once and seeded once from ``stream.env``; actions come from
    ``stream.policy``; exploring starts draw their state and first action from ``stream.env``.

    Args:
        env: an Environment with a Gymnasium version (``env.gymnasium_factory``).
        stream: the random streams of this source.
        max_steps: the step limit (default ``env.max_steps``); cut episodes are flagged truncated.

    Use as a context manager (or call :meth:`close`) to close the Gymnasium env.
    """

    def __init__(self, env: Environment, stream: Stream, max_steps: int | None = None) -> None:
        self._runner = _Runner(env, stream)
        self._env = env
        self._start_gen = stream.env
        self.max_steps = env.max_steps if max_steps is None else int(max_steps)

    def episode(self, probs: np.ndarray, exploring_start: bool = False) -> Episode:
        """Run one episode with ``pi(a | s) = probs[s, a]`` (float64 ``[n_states, n_actions]``, rows sum to 1).

        With ``exploring_start``, ``S_0`` is drawn uniformly from the env's exploring-start states and ``A_0``
        uniformly from the actions (Sutton & Barto, Monte Carlo ES), then ``pi`` acts. The start state is set by
        assigning ``unwrapped.s`` after ``reset``, which only toy-text envs with a ``P`` table support.

        Raises:
            McrlInputError: ``probs`` has the wrong shape, or exploring starts are not available for this env.
        """
        env = self._env
        probs = np.asarray(probs, dtype=np.float64)
        if probs.shape != (env.state_space.n, env.n_actions):
            raise McrlInputError(
                f"action probabilities have shape {probs.shape}, expected ({env.state_space.n}, {env.n_actions})"
            )
        rows = ActionRows(probs, env.state_space)
        runner = self._runner
        obs = runner.reset()
        first_action = -1
        if exploring_start:
            obs = self._set_exploring_start()
            first_action = int(self._start_gen.integers(env.n_actions))
        n_steps, terminated = runner.run(rows, obs, self.max_steps, first_action)
        _, states, actions, rewards, terminated_col, truncated_col = runner.columns([n_steps], [terminated])
        return Episode(states, actions, rewards, terminated_col, truncated_col)

    def _set_exploring_start(self):
        env, unwrapped = self._env, self._runner.gym_env.unwrapped
        if env.model is None or not hasattr(unwrapped, "P") or not hasattr(unwrapped, "s"):
            raise McrlInputError(
                f"{env.id}: exploring starts need a transition table (P) on the generic Gymnasium path; "
                "this env has none"
            )
        starts = env.exploring_start_states()
        obs = env.state_space.observation(int(starts[self._start_gen.integers(len(starts))]))
        unwrapped.s = obs
        return obs

    def close(self) -> None:
        self._runner.close()

    def __enter__(self) -> GymnasiumEpisodeSource:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()
