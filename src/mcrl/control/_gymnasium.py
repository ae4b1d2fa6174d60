"""Plain-Python control: the twin of :func:`mcrl.control._tabular.control_block_kernel`, and the generic Gymnasium path.

:func:`play_block` is the kernel's algorithm line for line, over an environment given as Python callables.
With a :class:`~mcrl.envs.TabularMDP`'s callables it draws the same random numbers as the compiled kernel, so the
tests can require identical ``Q``; with a Gymnasium env it is how control runs on any Gymnasium environment.
"""

from __future__ import annotations

import numpy as np

from mcrl._core.errors import McrlInputError
from mcrl._core.rng import Stream
from mcrl.control._schedules import EpsilonSchedule
from mcrl.control._tabular import CROSS_SUMS, EPISODES, N_SQUARES, SQUARED_SUMS, SQUARED_WEIGHTS, SQUARES, length_bins


def _greedy(num, den, dnum, dden, obs, n_actions):
    best, best_q = 0, -np.inf
    for a in range(n_actions):
        d = den[obs, a] + dden[obs, a]
        if d > 0.0 and (num[obs, a] + dnum[obs, a]) / d > best_q:
            best, best_q = a, (num[obs, a] + dnum[obs, a]) / d
    return best


def play_block(sums, stream: Stream, n_episodes: int, first_episode: int, *, algorithm: int,
               schedule: EpsilonSchedule, gamma: float, max_steps: int, reset, exploring_start, step):
    """One stream block of control in Python. ``reset(gen) -> obs``, ``exploring_start(gen) -> obs``,
    ``step(obs, a, gen) -> (obs', r, terminated, truncated)`` where ``gen`` is the block's environment generator
    (``truncated``: the environment's own time limit cut the episode)."""
    num, den = sums.num, sums.den
    n_obs, n_actions = num.shape
    dnum, dden = np.zeros_like(num), np.zeros_like(den)
    dvisits = np.zeros(num.shape, np.int64)
    dsq, lengths = np.zeros((n_obs, n_actions, N_SQUARES)), np.zeros(length_bins(max_steps), np.int64)
    sum_of_returns, sum_of_squares, n_steps, n_truncated, longest_overflow = 0.0, 0.0, 0, 0, 0
    for i in range(n_episodes):
        eps = schedule(first_episode + i)
        obs = exploring_start(stream.env) if algorithm == 0 else reset(stream.env)
        episode, terminated = [], False
        while len(episode) < max_steps:
            if algorithm == 0:
                a = (min(int(stream.policy.random() * n_actions), n_actions - 1) if not episode
                     else _greedy(num, den, dnum, dden, obs, n_actions))
                rho = 1.0
            else:
                greedy = _greedy(num, den, dnum, dden, obs, n_actions)
                u = stream.policy.random()
                a = min(int(u / eps * n_actions), n_actions - 1) if u < eps else greedy
                rho = 1.0 / (1.0 - eps + eps / n_actions) if a == greedy else 0.0  # pi(a | obs) / b(a | obs)
            next_obs, r, terminated, truncated = step(obs, a, stream.env)
            episode.append((obs, a, r, rho))
            obs = next_obs
            if terminated or truncated:
                break
        n_truncated += not terminated
        n_steps += len(episode)
        lengths[min(len(episode), len(lengths) - 1)] += 1
        if len(episode) >= len(lengths) - 1:
            longest_overflow = max(longest_overflow, len(episode))
        g, w = 0.0, 1.0
        if algorithm == 2:
            sums_of_episode = {}  # (s, a) -> the episode's (sum W G, sum W) of the pair so far
            for s, a, r, rho in reversed(episode):
                g = r + gamma * g
                if w > 0.0:
                    dden[s, a] += w
                    dnum[s, a] += w * g
                    wg = w * g
                    dsq[s, a, SQUARES] += wg * g
                    if (s, a) not in sums_of_episode:  # the pair's first visit of this episode
                        dsq[s, a, EPISODES] += 1.0
                        sums_of_episode[s, a] = (0.0, 0.0)
                    x, y = sums_of_episode[s, a]
                    dsq[s, a, SQUARED_SUMS] += (2.0 * x + wg) * wg
                    dsq[s, a, CROSS_SUMS] += x * w + y * wg + wg * w
                    dsq[s, a, SQUARED_WEIGHTS] += (2.0 * y + w) * w
                    sums_of_episode[s, a] = (x + wg, y + w)
                    dvisits[s, a] += 1
                    w *= rho
        else:
            first = {}
            for t, (s, a, _, _) in enumerate(episode):
                first.setdefault((s, a), t)
            for t in range(len(episode) - 1, -1, -1):
                s, a, r, _ = episode[t]
                g = r + gamma * g
                if first[(s, a)] == t:
                    dnum[s, a] += g
                    dden[s, a] += 1.0
                    dsq[s, a, SQUARES] += g * g
                    dvisits[s, a] += 1
        sum_of_returns += g
        sum_of_squares += g * g
    return (dnum, dden, dvisits, sum_of_returns, n_steps, n_truncated, sum_of_squares, dsq, lengths, longest_overflow)


def gymnasium_block_runner(env, algorithm: int, schedule: EpsilonSchedule, gamma: float, max_steps: int):
    """A block runner that plays episodes on the real Gymnasium env (one env instance per stream)."""
    if env.gymnasium_factory is None:
        raise McrlInputError(f"{env.id} has no Gymnasium version; use --backend compiled")
    instances: dict[int, object] = {}
    space = env.state_space

    def instance(gen):
        key = id(gen)
        if key not in instances:
            instances[key] = [env.gymnasium_factory(), False]
        return instances[key]

    def reset(gen):
        holder = instance(gen)
        seed = None if holder[1] else int(gen.integers(2**63))
        obs, _ = holder[0].reset(seed=seed)
        holder[1] = True
        return space.index(obs)

    def exploring_start(gen):
        holder = instance(gen)
        unwrapped = holder[0].unwrapped
        if not hasattr(unwrapped, "P") or env.model is None:
            raise McrlInputError(f"{env.id}: exploring starts need a compiled simulator or a P table; "
                                 "use --method on-policy or off-policy")
        reset(gen)
        states = env.exploring_start_states()
        unwrapped.s = int(states[min(int(gen.random() * len(states)), len(states) - 1)])
        return space.index(unwrapped.s)

    def step(s, a, gen):
        obs, r, terminated, truncated, _ = instance(gen)[0].step(a)
        return space.index(obs), float(r), bool(terminated), bool(truncated)

    def run(sums, stream, n_episodes, first_episode):
        return play_block(sums, stream, n_episodes, first_episode, algorithm=algorithm, schedule=schedule,
                          gamma=gamma, max_steps=max_steps, reset=reset, exploring_start=exploring_start, step=step)

    return run
