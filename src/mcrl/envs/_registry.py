"""``mcrl.make``: one entry point for mcrl's built-in environments and every finite Gymnasium env.

Ids are resolved in this order:

1. ``Blackjack-v1``: mcrl's compiled Blackjack (:func:`~mcrl.envs.make_blackjack`), which can still run on the
   real Gymnasium env with ``backend="gymnasium"``;
2. mcrl's built-ins (``mcrl/RandomWalk-v0`` and its aliases, ``mcrl/InfiniteVariance-v0``,
   ``mcrl/Racetrack-v0``, ``mcrl/DriftingBandit-v0``); the ``mcrl/`` prefix may be left out;
3. anything else goes to Gymnasium through :func:`~mcrl.envs.make_gymnasium_env`.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import json
from collections.abc import Callable, Sequence
from typing import Any

from mcrl._core.errors import McrlInputError
from mcrl.envs._base import Environment
from mcrl.envs._builtins import BUILTINS, COMPILED_ENVS, canonical_id, is_builtin


def make(env_id: str, *, backend: str = "auto", **options) -> Environment:
    """The environment ``env_id`` made with ``options``.

    Args:
        env_id: a built-in id (see :func:`list_environments`) or any Gymnasium id whose observations are
            ``Discrete`` or a ``Tuple`` of ``Discrete`` and whose actions are ``Discrete``.
        backend: ``"auto"``, ``"compiled"`` or ``"gymnasium"``; checked here so that asking for a backend the
            env lacks fails at once. The Environment keeps both when it has both; ``simulate`` picks one.
        options: keyword options of the built-in factory, or ``gymnasium.make`` kwargs (e.g.
            ``is_slippery=False``, ``max_episode_steps=50``).

    Raises:
        McrlInputError: unknown id, unknown or bad option, unsupported spaces, or a backend the env lacks.
    """
    from mcrl.envs._base import resolve_backend

    if not isinstance(env_id, str) or not env_id:
        raise McrlInputError(f"environment id must be a non-empty string, got {env_id!r}")
    canonical = canonical_id(env_id)
    if canonical in BUILTINS:
        env = make_builtin(canonical, options)
    else:
        from mcrl.envs._gymnasium import make_gymnasium_env

        env = make_gymnasium_env(env_id, **options)
    resolve_backend(env, backend)
    return env


def is_known_environment(env_id: str) -> bool:
    """Whether :func:`make` knows ``env_id``: a built-in or a registered Gymnasium id."""
    import gymnasium

    return is_builtin(env_id) or env_id in gymnasium.registry


def make_builtin(env_id: str, options: dict[str, Any]) -> Environment:
    """Call the factory of built-in ``env_id`` after checking ``options`` against its parameters.

    An option the id fixes (``n_states`` of ``mcrl/RandomWalk5-v0``) may be given at its fixed value, as the env's
    ``options`` record it (a run record or a log makes the env again from them)."""
    entry = BUILTINS[env_id]
    factory = load_factory(entry.factory)
    valid = [name for name in inspect.signature(factory).parameters if name not in entry.fixed]
    for key, value in options.items():
        if key in entry.fixed and value != entry.fixed[key]:
            general = [other for other, e in BUILTINS.items() if e.factory == entry.factory and not e.fixed]
            raise McrlInputError(f"{env_id} has {key}={entry.fixed[key]!r}, not {value!r}"
                                 + (f" (other values: {general[0]} with {key}=...)" if general else ""))
        if key not in valid and key not in entry.fixed:
            listing = ", ".join(valid) if valid else "none"
            raise McrlInputError(f"{env_id}: unknown option {key!r}; valid options: {listing}")
    env = factory(**{**entry.fixed, **options})
    return env if env.id == env_id else dataclasses.replace(env, id=env_id)


def load_factory(path: str) -> Callable[..., Environment]:
    """The function named by ``"module:function"`` (built-ins are imported only when made)."""
    module_name, function_name = path.split(":")
    return getattr(importlib.import_module(module_name), function_name)


def parse_env_options(items: Sequence[str]) -> dict[str, Any]:
    """``{"KEY": value}`` from the CLI's repeated ``--env-option KEY=VALUE``.

    A value is read as a JSON literal when it is one (``true``, ``0.2``, ``[1, 0, 0]``, ``"4x4"``, ``null``),
    also accepting Python's ``True``/``False``/``None``; anything else is kept as the string it is
    (``map_name=8x8``).

    Raises:
        McrlInputError: an item without ``=``, an empty or non-identifier key, or a key given twice.
    """
    options: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep:
            raise McrlInputError(f"env option {item!r} must be KEY=VALUE")
        if not key.isidentifier():
            raise McrlInputError(f"env option {item!r}: {key!r} is not a valid option name")
        if key in options:
            raise McrlInputError(f"env option {key!r} is given twice")
        options[key] = option_value(text.strip())
    return options


PYTHON_LITERALS = {"True": True, "False": False, "None": None}


def option_value(text: str) -> Any:
    """The JSON (or Python ``True``/``False``/``None``) literal ``text`` denotes, else ``text`` itself."""
    if text in PYTHON_LITERALS:
        return PYTHON_LITERALS[text]
    try:
        return json.loads(text)
    except (ValueError, RecursionError):  # not JSON, or nested too deeply to be an option's value: the text
        return text


def list_environments() -> list[tuple[str, str]]:
    """``(id, summary)`` of every built-in, then the Gymnasium families the generic path handles (help text)."""
    entries = [(env_id, entry.summary) for env_id, entry in BUILTINS.items()]
    entries.append((
        "FrozenLake-v1, FrozenLake8x8-v1, CliffWalking-v1, Taxi-v4, ...",
        "any Gymnasium id with Discrete or Tuple-of-Discrete observations and Discrete actions "
        "(compiled from the P table when the env has one)",
    ))
    entries.append((", ".join(COMPILED_ENVS),
                    "learned agents (predict, audit with --policy given as code or ONNX): compiled twins of "
                    "Gymnasium's classic control (its steps bit for bit; resets drawn otherwise, so one seed gives "
                    "other episodes)"))
    entries.append(("any other Gymnasium id", "learned agents, through Gymnasium's vector API (Box or Discrete "
                    "observations, Discrete actions)"))
    return entries
