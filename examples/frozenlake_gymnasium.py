"""Any finite Gymnasium environment through the generic path: Monte Carlo on FrozenLake-v1.

    python examples/frozenlake_gymnasium.py [EPISODES]

``backend="gymnasium"`` steps the real Gymnasium environment in Python, the path every finite Gymnasium env can
take. FrozenLake also exposes its transition table, so mcrl knows the exact values to compare with, and builds a
compiled simulator from the table, which the control run below uses (``backend="auto"``). Discounting
(gamma = 0.95) makes shorter routes to the goal worth more.
"""

import sys

import numpy as np

import mcrl

episodes = int(sys.argv[1]) if len(sys.argv) > 1 else 20_000
gamma = 0.95

env = mcrl.make("FrozenLake-v1", map_name="4x4", is_slippery=True)
random_policy = mcrl.uniform_policy(env.state_space, env.n_actions)

# Prediction of the random policy, episodes played by gymnasium.make("FrozenLake-v1") itself.
estimate = mcrl.predict_policy(env, random_policy, episodes, gamma=gamma, backend="gymnasium", seed=0)
exact = mcrl.evaluate_policy(env.model, random_policy, gamma)
seen = estimate.episodes_visiting > 0
z = (estimate.values[seen] - exact.v[seen]) / estimate.standard_error[seen]
print(f"random policy, {estimate.n_episodes:,} Gymnasium episodes in {estimate.seconds:.1f} s: "
      f"v(start) {estimate.values[0]:.4f} +- {2 * estimate.standard_error[0]:.4f} (exact {exact.v[0]:.4f}); "
      f"largest |z| over {seen.sum()} states {np.abs(z).max():.1f}")

# Control, ten times the episodes, on the compiled simulator built from the same table.
result = mcrl.mc_on_policy(env, 10 * episodes, gamma=gamma, schedule=mcrl.EpsilonSchedule("constant", 0.3), seed=0)
learned = mcrl.evaluate_policy(env.model, result.policy.probs, gamma)
optimal = mcrl.solve_optimal(env.model, gamma)
arrows = np.array(["\u2190", "\u2193", "\u2192", "\u2191"])  # FrozenLake's actions 0..3: left, down, right, up
desc = ["SFFF", "FHFH", "FFFH", "HFFG"]
print(f"on-policy MC control, {result.n_episodes:,} episodes in {result.seconds:.1f} s; greedy policy:")
for row in range(4):
    cells = [desc[row][col] if desc[row][col] in "HG" else arrows[result.policy.greedy_actions()[4 * row + col]]
             for col in range(4)]
    print("   " + " ".join(cells))
print(f"value of the start state: learned greedy policy {learned.start_value:.3f}, optimal {optimal.start_value:.3f}")
