"""Monte Carlo control on Blackjack: exploring starts and an epsilon-soft policy (Sutton & Barto 5.3 and 5.4).

    python examples/blackjack_control.py [EPISODES]

Both learned greedy policies are compared, state by state, with the optimal policy dynamic programming finds on
Blackjack's exact model, over the 200 states of Figure 5.2.
"""

import sys

import numpy as np

import mcrl

episodes = int(sys.argv[1]) if len(sys.argv) > 1 else 2_000_000

env = mcrl.make("Blackjack-v1")
optimal = mcrl.solve_optimal(env.model)
states = env.exploring_start_states()  # player 12..21 x dealer A..10 x usable ace: Figure 5.2's states

runs = {
    "exploring starts": mcrl.mc_exploring_starts(env, episodes, seed=0),
    "on-policy, epsilon 0.1": mcrl.mc_on_policy(env, episodes, schedule=mcrl.EpsilonSchedule("constant", 0.1),
                                                seed=0),
}
player_sum = env.state_space.components(np.arange(env.state_space.n))[0]
for name, result in runs.items():
    agree = optimal.optimal_actions[states, result.policy.greedy_actions()[states]]
    # Exploring starts never visit sums below 12 (hitting there is always right), so the played policy hits there.
    played = np.where(player_sum < 12, 1, result.policy.greedy_actions())
    policy = mcrl.deterministic_policy(env.state_space, played, env.n_actions)
    learned = mcrl.evaluate_policy(env.model, policy.probs)
    print(f"{name:24} {result.n_episodes:,} episodes in {result.seconds:.2f} s: optimal in {agree.sum()} of "
          f"{len(states)} states; expected return {learned.start_value:+.4f} (optimal {optimal.start_value:+.4f})")

# The usable-ace "notch" of Figure 5.2: hit a soft 18 against the dealer's ace.
notch = env.state_space.index((18, 1, 1))
best = env.action_names[int(np.argmax(optimal.policy[notch]))]
learned = env.action_names[int(runs["exploring starts"].policy.greedy_actions()[notch])]
print(f"soft 18 against an ace: optimal {best}, learned by exploring starts {learned}")
