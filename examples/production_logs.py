"""Judge a new policy from a service's logs before shipping it: feature-vector observations, session ids, a target
policy and a Q model given as code (docs/production-logs.md).

Run: python examples/production_logs.py [N_SESSIONS [LOG_PATH]]   (default 5000 sessions, a temporary folder)

A toy service: each step of a session shows 4 features, the policy picks one of 3 actions, the reward is a linear
function of the features for that action plus noise, and a session goes on with probability 0.8 (at most 20
steps). The deployed (behaviour) policy and the new (target) policy are softmax policies over the features. The
script logs N_SESSIONS sessions of the deployed policy as RLlib's offline JSON Lines would (``eps_id``, ``obs``,
``action_prob``), evaluates the target from them with the Python API, and checks the estimates against the
target's value measured on-policy (Monte Carlo, 200,000 sessions). This file is also the target's code:
``mcrl evaluate LOGS --target examples/production_logs.py:target_policy --q-model examples/production_logs.py:q_model``.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np

N_FEATURES, N_ACTIONS, GO_ON, MAX_STEPS = 4, 3, 0.8, 20
REWARD_WEIGHTS = np.array([[1.0, 0.0, 0.5, 0.0], [0.0, 1.0, 0.0, 0.5], [0.3, 0.3, 0.3, 0.3]])
BEHAVIOR_WEIGHTS = np.array([[0.2, 0.0, 0.0, 0.1], [0.0, 0.2, 0.1, 0.0], [0.0, 0.0, 0.0, 0.0]])
TARGET_WEIGHTS = 1.5 * REWARD_WEIGHTS


def softmax_policy(weights: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """Probabilities ``[n, k]`` of ``softmax(obs @ weights.T)`` for observations ``[n, d]``."""
    z = obs @ weights.T
    z -= z.max(axis=1, keepdims=True)
    p = np.exp(z)
    return p / p.sum(axis=1, keepdims=True)


def target_policy(obs: np.ndarray) -> np.ndarray:
    """The new policy: observations float64 ``[n, 4]`` -> probabilities ``[n, 3]`` (the --target contract)."""
    return softmax_policy(TARGET_WEIGHTS, obs)


def q_model(obs: np.ndarray) -> np.ndarray:
    """A team's action-value model: the expected immediate reward of each action (it ignores the rest of the
    session, so it is biased; the doubly robust estimate stays unbiased and has a smaller variance)."""
    return obs @ REWARD_WEIGHTS.T


def sessions(weights: np.ndarray, n: int, rng: np.random.Generator) -> list[dict]:
    """``n`` sessions of the softmax policy ``weights``, one dict per step in RLlib's offline column names."""
    rows = []
    for session in range(n):
        for t in range(MAX_STEPS):
            obs = rng.normal(size=N_FEATURES)
            probs = softmax_policy(weights, obs[None, :])[0]
            action = int(rng.choice(N_ACTIONS, p=probs))
            ends = rng.random() > GO_ON or t == MAX_STEPS - 1
            rows.append({"eps_id": f"user-{session:06d}", "t": t, "obs": obs.round(6).tolist(), "action": action,
                         "reward": float(REWARD_WEIGHTS[action] @ obs + rng.normal(scale=0.5)),
                         "terminated": bool(ends and t < MAX_STEPS - 1), "truncated": bool(ends and t == MAX_STEPS - 1),
                         "action_prob": float(probs[action])})
            if ends:
                break
    return rows


def on_policy_value(n: int, rng: np.random.Generator) -> tuple[float, float]:
    """The target's value (mean return of a session) and its standard error, by running it: vectorised over
    sessions, step by step."""
    returns, alive = np.zeros(n), np.ones(n, bool)
    for _ in range(MAX_STEPS):
        obs = rng.normal(size=(n, N_FEATURES))
        probs = target_policy(obs)
        action = (rng.random((n, 1)) > np.cumsum(probs, axis=1)).sum(axis=1)
        reward = (REWARD_WEIGHTS[action] * obs).sum(axis=1) + rng.normal(scale=0.5, size=n)
        returns += np.where(alive, reward, 0.0)
        alive &= rng.random(n) <= GO_ON
    return float(returns.mean()), float(returns.std(ddof=1) / np.sqrt(n))


def main(n_sessions: int, logs: Path | None = None) -> None:
    from mcrl import evaluate_estimators, load_for_evaluation

    rng = np.random.default_rng(2026)
    if logs is None:
        logs = Path(tempfile.mkdtemp(prefix="mcrl-production-")) / "sessions.jsonl"
    logs.write_text("".join(json.dumps(row) + "\n" for row in sessions(BEHAVIOR_WEIGHTS, n_sessions, rng)))
    truth, truth_se = on_policy_value(200_000, rng)
    print(f"logged {n_sessions} sessions of the deployed policy to {logs}")
    print(f"target value measured on-policy: {truth:.4f} (standard error {truth_se:.4f})")

    columns = {"episode_id": "eps_id", "behavior_prob": "action_prob", "observation": "obs"}
    loaded = load_for_evaluation(logs, target_policy, columns=columns, q_model=q_model)
    print(f"read {loaded.n_rows} steps of {loaded.n_episodes_read} sessions, "
          f"{loaded.skipped.n_episodes} set aside")
    estimates = evaluate_estimators(loaded.data, ("ois", "wis", "pdis", "wpdis", "dr", "wdr"), ci="t")
    for name, estimate in estimates.items():
        low, high = estimate.confidence_interval()
        z = (estimate.value - truth) / np.hypot(estimate.standard_error, truth_se)
        print(f"{name:5}: {estimate.value:8.4f}  95% [{low:8.4f}, {high:8.4f}]  width {high - low:.4f}  "
              f"z against the on-policy value {z:+.2f}")
    print("the same from the command line:")
    print(f"  mcrl evaluate {logs} --target {__file__}:target_policy --q-model {__file__}:q_model "
          "--column episode_id=eps_id --column behavior_prob=action_prob --column observation=obs --ci t")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 5_000, Path(sys.argv[2]) if len(sys.argv) > 2 else None)
