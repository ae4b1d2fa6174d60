"""First-visit Monte Carlo prediction on Blackjack (Sutton & Barto Example 5.1), checked against the exact values.

    python examples/blackjack_prediction.py [EPISODES]

The policy sticks on 20 or 21 and hits otherwise. Each state's estimate comes with a standard error; the exact
values come from dynamic programming on Blackjack's model.
"""

import sys

import numpy as np

import mcrl

episodes = int(sys.argv[1]) if len(sys.argv) > 1 else 500_000

env = mcrl.make("Blackjack-v1")
policy = mcrl.blackjack_threshold_policy(20)
estimate = mcrl.predict_policy(env, policy, episodes, method="first-visit", seed=0)
exact = mcrl.evaluate_policy(env.model, policy)

print(f"{estimate.n_episodes:,} episodes in {estimate.seconds:.2f} s")
print("state (player, dealer, usable ace)   estimate +- 2 SE     exact")
for state in [(13, 2, 0), (16, 10, 0), (20, 10, 0), (21, 1, 1), (18, 7, 1)]:
    s = env.state_space.index(state)
    print(f"{state!s:36} {estimate.values[s]:+.3f} +- {2 * estimate.standard_error[s]:.3f}   {exact.v[s]:+.3f}")

low, high = estimate.confidence_interval(0.99)
seen = estimate.episodes_visiting >= 30
covered = (low[seen] <= exact.v[seen]) & (exact.v[seen] <= high[seen])
print(f"99% intervals cover the exact value in {covered.mean():.1%} of {seen.sum()} visited states")
print(f"largest |estimate - exact|: {np.abs(estimate.values[seen] - exact.v[seen]).max():.4f}")
