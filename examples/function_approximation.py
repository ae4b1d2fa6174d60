"""Monte Carlo against TD with state aggregation on the 1000-state random walk (Sutton & Barto Examples 9.1, 9.2),
and the audit of the TD-trained critic against Monte Carlo returns.

    python examples/function_approximation.py [EPISODES]

Gradient and least-squares Monte Carlo settle at the mu-weighted projection of the true values onto the 10 groups
(the best the features allow); semi-gradient TD(0) settles at its fixed point, farther from the truth at both ends
of the walk. Both targets come from dynamic programming on the walk's model. The audit then treats the TD weights
as a critic and compares them with the Monte Carlo returns of fresh episodes, as one would check a critic trained
elsewhere: its pooled bias is near 0 and its verdict "consistent", because the critic is too shallow at both ends
(above the returns at the left end, below them at the right) and the two cancel; the calibration deciles printed
last show the ends, outside their intervals. A pooled bias alone does not clear a critic.
"""

import sys

import numpy as np

import mcrl

episodes = int(sys.argv[1]) if len(sys.argv) > 1 else 100_000

env = mcrl.make("mcrl/RandomWalk1000-v0")
policy = mcrl.uniform_policy(env.state_space, env.n_actions)
features = mcrl.parse_features("aggregate:100", low=[0], high=[1000])  # 10 groups of 100 states
x = features.transform(np.arange(1000.0)[:, None])
v_true = mcrl.evaluate_policy(env.model, policy).v
projection = x @ mcrl.value_projection(env.model, policy, x)
fixed_point = x @ mcrl.td_fixed_point(env.model, policy, x)

runs = {
    "gradient MC (alpha 2e-5)": mcrl.predict_approximate(env, policy, features, episodes, algorithm="gradient-mc",
                                                         step_size=2e-5, seed=0),
    "least-squares MC": mcrl.predict_approximate(env, policy, features, episodes // 2,
                                                 algorithm="least-squares-mc", seed=0),
    "semi-gradient TD(0) (alpha 2e-4)": mcrl.predict_approximate(env, policy, features, episodes,
                                                                 algorithm="semi-gradient-td", step_size=2e-4,
                                                                 seed=0),
}
print(f"{'method':34} {'max |v - projection|':>21} {'max |v - TD fixed point|':>25} {'max |v - v_pi|':>15}")
for name, result in runs.items():
    v = result.values
    print(f"{name:34} {np.abs(v - projection).max():21.4f} {np.abs(v - fixed_point).max():25.4f} "
          f"{np.abs(v - v_true).max():15.4f}")

td_weights = runs["semi-gradient TD(0) (alpha 2e-4)"].weights
audit = mcrl.audit_critic("mcrl/RandomWalk1000-v0", lambda obs: np.ones((len(obs), 1)),
                          lambda obs: features.transform(obs) @ td_weights, 3000, seed=1)
low, high = audit.calibration[0], audit.calibration[-1]
print(f"audit of the TD critic over {len(audit.evaluation.episodes.returns):,} Monte Carlo episodes: pooled bias "
      f"{audit.bias.value:+.4f} (standard error {audit.bias.standard_error:.4f}), {audit.verdict}")
print(f"lowest decile: critic {low['critic_mean']:+.3f}, returns {low['return_mean']:+.3f} "
      f"[{low['return_ci'][0]:+.3f}, {low['return_ci'][1]:+.3f}]")
print(f"highest decile: critic {high['critic_mean']:+.3f}, returns {high['return_mean']:+.3f} "
      f"[{high['return_ci'][0]:+.3f}, {high['return_ci'][1]:+.3f}]")
