"""The policies a command line names: the built-ins (``uniform``, ``random``, Blackjack's ``stickN``) or a file."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

from mcrl._core.errors import McrlInputError
from mcrl.policies._tabular import TabularPolicy, uniform_policy

BUILTINS = "uniform, random (= uniform), stick12 .. stick21 (Blackjack: stick on N or more)"


def policy_from_spec(spec: str, env) -> TabularPolicy:
    """The policy a command line names: a built-in (``uniform``, ``random``, ``stickN``) or a policy file.

    ``env`` is an :class:`~mcrl.envs.Environment`; a file is loaded over its state space and actions and must
    not name another environment.

    Args:
        spec: ``"uniform"`` or ``"random"`` (the same uniform policy, named as given), ``"stickN"`` (Blackjack only,
            ``N`` in 12..21), or a ``.json`` / ``.parquet`` path; McrlInputError for anything else.
        env: the :class:`~mcrl.envs.Environment` whose state space and actions the policy is over (or an object
            with its ``state_space``, ``n_actions`` and ``id``, as a log's recorded spaces).
    """
    if not isinstance(spec, str):
        raise McrlInputError(f"a policy is a built-in name or a file path, got {spec!r}")
    if not all(hasattr(env, name) for name in ("state_space", "n_actions", "id")):
        raise McrlInputError(f"env must be an mcrl Environment (mcrl.make(env_id)), got {type(env).__name__}")
    name = spec.strip()
    if name in ("uniform", "random"):
        return dataclasses.replace(uniform_policy(env.state_space, env.n_actions), name=name)
    stick = re.fullmatch(r"stick([1-9][0-9]*)", name)  # not stick012
    if stick:
        return stick_policy(int(stick.group(1)), env)
    path = Path(name)
    if path.suffix.lower() in (".json", ".parquet"):
        from mcrl.policies._files import load_policy  # pyarrow, for Parquet files, only when a file is named

        return load_policy(path, env.state_space, env.n_actions, env_id=env.id)
    hint = " (policy files must end in .json or .parquet)" if path.exists() else ""
    raise McrlInputError(
        f"unknown policy {spec!r}{hint}; use a built-in ({BUILTINS}) or a .json/.parquet file"
    )


def stick_policy(threshold: int, env) -> TabularPolicy:
    """Blackjack's "stick on ``threshold`` or more, else hit" (Sutton & Barto example 5.1 uses 20)."""
    if env.id is None or not env.id.startswith("Blackjack"):
        raise McrlInputError(f"policy stick{threshold} is for Blackjack, not "
                             f"{env.id or 'an environment the logs do not name'}")
    from mcrl.envs._blackjack import STICK_THRESHOLDS, blackjack_threshold_policy

    if threshold not in STICK_THRESHOLDS:
        raise McrlInputError(
            f"policy stick{threshold}: the threshold must be in "
            f"{STICK_THRESHOLDS.start}..{STICK_THRESHOLDS.stop - 1}"
        )
    policy = blackjack_threshold_policy(threshold)
    if policy.state_space != env.state_space or policy.n_actions != env.n_actions:
        raise McrlInputError(f"policy stick{threshold} needs mcrl's Blackjack-v1 observations and actions")
    return policy
