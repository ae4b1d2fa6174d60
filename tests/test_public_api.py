import importlib

import pytest

import mcrl


def test_every_export_resolves():
    for name in mcrl.__all__:
        assert getattr(mcrl, name) is not None, name


def test_import_is_light():
    # The CLI's start-up time depends on `import mcrl` not pulling in the heavy libraries.
    import subprocess
    import sys

    heavy = ("numba", "scipy", "matplotlib", "pyarrow", "gymnasium")
    code = f"import sys, mcrl; print(' '.join(m for m in {heavy!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == ""
    assert importlib.import_module("mcrl").__version__


def test_the_docs_python_examples_import_public_names_only():
    """A user copies the examples: they must name ``mcrl`` or a subpackage's ``__all__``, not a private module."""
    import re
    from pathlib import Path

    docs = Path(__file__).resolve().parents[1] / "docs"
    private = re.compile(r"^\s*(from|import)\s+mcrl(\.\w+)*\._\w+", re.MULTILINE)
    found = []
    for page in [*sorted(docs.glob("*.md")), docs.parent / "README.md"]:
        for block in re.findall(r"```python\n(.*?)```", page.read_text(encoding="utf-8"), re.DOTALL):
            found += [f"{page.name}: {match.group(0).strip()}" for match in private.finditer(block)]
    assert not found
    for line in re.findall(r"^\s*from\s+(mcrl(?:\.\w+)?)\s+import\s+(.+)$",
                           "\n".join(p.read_text(encoding="utf-8") for p in docs.glob("*.md")), re.MULTILINE):
        module = importlib.import_module(line[0])
        names = [name.strip(" ()") for name in line[1].split("#")[0].split(",") if name.strip(" ()")]
        assert all(name.split(" as ")[0] in module.__all__ for name in names), line


def _bad_calls():
    import numpy as np

    env = mcrl.make("Blackjack-v1")
    uniform = mcrl.uniform_policy(env.state_space, 2)
    states = mcrl.make("FrozenLake-v1").state_space
    cartpole = lambda obs: np.full((len(obs), 2), 0.5)  # noqa: E731
    return {
        "evaluate_agent n_episodes -1": lambda: mcrl.evaluate_agent("CartPole-v1", cartpole, -1),
        "audit_critic n_episodes 0": lambda: mcrl.audit_critic("CartPole-v1", cartpole, lambda o: o[:, 0], 0),
        "evaluate_agent seed -1": lambda: mcrl.evaluate_agent("CartPole-v1", cartpole, 10, seed=-1),
        "policy_from_spec env None": lambda: mcrl.policy_from_spec("stick20", None),
        "simulate policy None": lambda: mcrl.simulate(env, None, 10),
        "simulate env id": lambda: mcrl.simulate("Blackjack-v1", uniform, 10),
        "simulate threads 0": lambda: mcrl.simulate(env, uniform, 10, threads=0),
        "simulate n_streams 0": lambda: mcrl.simulate(env, uniform, 10, n_streams=0),
        "predict_policy threads 0": lambda: mcrl.predict_policy(env, uniform, 10, threads=0),
        "uniform_policy 0 actions": lambda: mcrl.uniform_policy(states, 0),
        "deterministic_policy action 7": lambda: mcrl.deterministic_policy(states, np.full(16, 7), 4),
        "greedy_policy all NaN": lambda: mcrl.greedy_policy(np.full((16, 4), np.nan), states),
        "epsilon_greedy_policy all NaN": lambda: mcrl.epsilon_greedy_policy(np.full((16, 4), np.nan), 0.1, states),
        "mc_on_policy schedule 0.1": lambda: mcrl.mc_on_policy(env, 10, schedule=0.1),
        "effective_sample_size text": lambda: mcrl.effective_sample_size(["a"]),
        "spawn_streams 0": lambda: mcrl.spawn_streams(0, 0),
        "compare_policies n_streams 0": lambda: mcrl.compare_policies(env, uniform, uniform, 100, n_streams=0),
        "epsilon_greedy_policy epsilon text": lambda: mcrl.epsilon_greedy_policy(np.zeros((16, 4)), "a", states),
        "control_seeds unknown option": lambda: mcrl.control_seeds(env, "on-policy", 10, seeds=2,
                                                                   confidence_level=0.9),
    }


@pytest.mark.parametrize("name", list(_bad_calls()))
def test_bad_arguments_raise_one_mcrl_input_error(name):
    """Each raised something else (IndexError, ZeroDivisionError, TypeError, AttributeError, numpy's ValueError)
    or was accepted (threads 0, n_streams 0, a greedy policy of NaN)."""
    with pytest.raises(mcrl.McrlInputError) as raised:
        _bad_calls()[name]()
    assert "\n" not in str(raised.value)


def test_multi_seed_results_are_strict_json():
    """States a seed never visits are NaN in the summaries: to_dict() wrote them as NaN, not null."""
    import json

    env = mcrl.make("Blackjack-v1")
    result = mcrl.control_seeds(env, "on-policy", 500, seeds=3)
    json.dumps(result.to_dict(), allow_nan=False)
    json.dumps(mcrl.predict_seeds(env, mcrl.uniform_policy(env.state_space, 2), 200, seeds=3).to_dict(),
               allow_nan=False)
