"""Off-policy evaluation of a new policy from logged episodes (Sutton & Barto 5.5, and beyond).

    python examples/evaluate_logs.py [EPISODES]

A uniformly random Blackjack player is logged to a Parquet file; the logs are then read back and used to estimate
the value of the stick-on-20 policy, which never played, by ordinary and weighted importance sampling (and their
per-decision forms), with bootstrap intervals and diagnostics. The exact answer is known from the model.
"""

import sys
import tempfile
from pathlib import Path

import mcrl

episodes = int(sys.argv[1]) if len(sys.argv) > 1 else 100_000

env = mcrl.make("Blackjack-v1")
behaviour = mcrl.uniform_policy(env.state_space, env.n_actions)
target = mcrl.blackjack_threshold_policy(20)

with tempfile.TemporaryDirectory() as folder:
    logs = mcrl.write_episodes(mcrl.simulate(env, behaviour, episodes, seed=0), Path(folder) / "logs.parquet",
                               env_id=env.id)
    loaded = mcrl.load_for_evaluation(logs, target, env=env)

estimates = mcrl.evaluate_estimators(loaded.data, ["ois", "wis", "pdis", "wpdis"], ci="bootstrap-bca",
                                     n_resamples=500)
diagnostics = mcrl.diagnose(loaded.data)
truth = mcrl.evaluate_policy(env.model, target).start_value

print(f"{loaded.data.episodes.n_episodes:,} logged episodes of the random player; true value of stick20 {truth:+.4f}")
for name, estimate in estimates.items():
    low, high = estimate.confidence_interval()
    print(f"  {name:6} {estimate.value:+.4f}  95% interval [{low:+.4f}, {high:+.4f}]")
print(f"effective sample size {diagnostics.ess:,.0f} of {loaded.data.episodes.n_episodes:,} episodes; "
      f"{diagnostics.zero_weight_share:.0%} of episodes have weight 0 (the target would not have played them)")
