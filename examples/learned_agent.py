"""A learned agent's Monte Carlo value, and the audit of a TD-trained critic against Monte Carlo returns
(docs/learned-agents.md).

Run: python examples/learned_agent.py [EPISODES]

The agent balances CartPole with a softmax policy over its 4 observations. Its critic is a linear value function
over quadratic features, trained the way a TD learner trains it: the least-squares TD fixed point (LSTD(0), Sutton &
Barto section 9.8) of transitions of the policy, with gamma 0.99. A second critic fits the same features to the
Monte Carlo returns by least squares instead. ``mcrl.audit_critic`` rolls the policy out again and measures each
critic's bias against fresh Monte Carlo returns: the TD fixed point is biased where the features cannot represent
the value (the bootstrapped targets carry the approximation error from step to step: here it overestimates by about
8); the Monte Carlo fit's bias is only what fitting on 100 episodes leaves (about 2).
"""

from __future__ import annotations

import sys

import numpy as np

GAMMA = 0.99
POLICY_WEIGHTS = np.array([[0.0, -0.3, -4.0, -1.0], [0.0, 0.3, 4.0, 1.0]])


def policy(obs: np.ndarray) -> np.ndarray:
    """Observations ``[n, 4]`` -> probabilities of pushing left and right ``[n, 2]``."""
    z = obs @ POLICY_WEIGHTS.T
    p = np.exp(z - z.max(axis=1, keepdims=True))
    return p / p.sum(axis=1, keepdims=True)


def features(obs: np.ndarray) -> np.ndarray:
    """``[1, o, o^2]``: 9 features of each observation."""
    return np.concatenate([np.ones((len(obs), 1)), obs, obs**2], axis=1)


def transitions(n_episodes: int, seed: int) -> tuple[np.ndarray, ...]:
    """``(obs, reward, next_obs, ended, return)`` of every step of the policy in one Gymnasium env."""
    import gymnasium

    env = gymnasium.make("CartPole-v1")
    rng = np.random.default_rng(seed)
    rows = []
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=seed + episode)
        steps, done = [], False
        while not done:
            action = int(rng.random() >= policy(np.asarray(obs, float)[None, :])[0, 0])
            next_obs, reward, terminated, truncated, _ = env.step(action)
            steps.append((np.asarray(obs, float), reward, np.asarray(next_obs, float), terminated))
            obs, done = next_obs, terminated or truncated
        g = 0.0
        for step in reversed(steps):
            g = step[1] + GAMMA * g
            rows.append((*step, g))
    env.close()
    return tuple(np.array(column) for column in zip(*rows, strict=True))


def main(n_episodes: int) -> None:
    import mcrl

    obs, reward, next_obs, terminated, g = transitions(100, seed=1)
    phi, phi_next = features(obs), features(next_obs) * ~terminated[:, None]
    td_weights = np.linalg.solve(phi.T @ (phi - GAMMA * phi_next) + 1e-6 * np.eye(9), phi.T @ reward)
    mc_weights = np.linalg.lstsq(phi, g, rcond=None)[0]
    print(f"critics trained on {len(reward)} steps of 100 episodes")

    value = mcrl.evaluate_agent("CartPole-v1", policy, n_episodes, seed=2, gamma=GAMMA)
    low, high = value.confidence_interval()
    print(f"start value (gamma {GAMMA}): {value.value:.3f}, 95% [{low:.3f}, {high:.3f}] over {n_episodes} episodes")
    for name, weights in (("TD(0) fixed point", td_weights), ("Monte Carlo fit", mc_weights)):
        audit = mcrl.audit_critic("CartPole-v1", policy, lambda o, w=weights: features(o) @ w, n_episodes, seed=3,
                                  gamma=GAMMA)
        b = audit.bias
        print(f"{name:18}: bias {b.value:+.3f}, 95% [{b.interval[0]:+.3f}, {b.interval[1]:+.3f}], at the start "
              f"{audit.start_bias.value:+.3f}; {audit.verdict}")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 2000)
