"""tests.twins.control."""

from __future__ import annotations

import numpy as np

from mcrl.control._gymnasium import play_block
from mcrl.control._schedules import EpsilonSchedule


def tabular_callables(params):
    """``reset``, ``exploring_start`` and ``step`` of a TabularParams model, drawing as the compiled kernels do."""

    def pick(cumprob, lo, hi, u):
        k = lo
        while k < hi - 1 and u >= cumprob[k]:
            k += 1
        return k

    def reset(gen):
        return int(params.initial_states[pick(params.initial_cumprob, 0, len(params.initial_cumprob), gen.random())])

    def exploring_start(gen):
        n = len(params.es_states)
        return int(params.es_states[min(int(gen.random() * n), n - 1)])

    def step(s, a, gen):
        pair = s * params.n_actions + a
        k = pick(params.cumprob, params.offsets[pair], params.offsets[pair + 1], gen.random())
        return int(params.next_state[k]), float(params.reward[k]), bool(params.terminated[k]), False

    return reset, exploring_start, step


def tabular_block_runner_reference(params, algorithm: int, schedule: EpsilonSchedule, gamma: float, max_steps: int):
    """A block runner over a tabular model (observation index == model state) in plain Python."""
    if not np.array_equal(params.observation_index, np.arange(len(params.observation_index))):
        raise ValueError("the Python twin needs a model whose states are its observations")
    reset, exploring_start, step = tabular_callables(params)

    def run(sums, stream, n_episodes, first_episode):
        return play_block(sums, stream, n_episodes, first_episode, algorithm=algorithm, schedule=schedule,
                          gamma=gamma, max_steps=max_steps, reset=reset, exploring_start=exploring_start, step=step)

    return run
