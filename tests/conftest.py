"""Small models shared by the tests, built inline so each test states its own ground truth."""

import contextlib
import io
import os
import subprocess

import numpy as np
import pytest
from hypothesis import settings

from mcrl._core.spaces import StateSpace
from mcrl.envs._base import Environment
from mcrl.envs._tabular import TabularMDP

# Property tests draw the same examples on every run, so the suite never fails by chance; HYPOTHESIS_PROFILE=explore
# draws new ones (hypothesis's database keeps any failure found that way for the next runs).
settings.register_profile("repeatable", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "repeatable"))


def tabular_env(outcomes, initial_probs, env_id="test-mdp", max_steps=10_000) -> Environment:
    model = TabularMDP.from_outcomes(outcomes, np.asarray(initial_probs, float))
    return Environment(env_id, {}, StateSpace.discrete(model.n_states), model.n_actions, max_steps=max_steps,
                       kernel_params=model.kernel_params(), model=model)


@pytest.fixture
def infinite_variance_env() -> Environment:
    """Sutton & Barto Example 5.5: left (0) returns with p 0.9 (reward 0) or ends with +1; right (1) ends, 0."""
    return tabular_env([[[(0.9, 0, 0.0, False), (0.1, 0, 1.0, True)], [(1.0, 0, 0.0, True)]]], [1.0])


@pytest.fixture
def random_walk_env() -> Environment:
    """Example 6.2's five-state walk, one action: true values 1/6 .. 5/6."""
    outcomes = []
    for s in range(5):
        left = (0.5, max(s - 1, 0), 0.0, s == 0)
        right = (0.5, min(s + 1, 4), 1.0 if s == 4 else 0.0, s == 4)
        outcomes.append([[left, right]])
    return tabular_env(outcomes, [0, 0, 1, 0, 0])


@pytest.fixture
def corridor_env() -> Environment:
    """A deterministic corridor of 4 states, actions left (0) / right (1), -1 per step, exit on the right of 3.

    Moving left in state 0 stays in 0. Optimal: always right; v*(s) = -(4 - s); the start is state 0.
    """
    outcomes = []
    for s in range(4):
        left = [(1.0, max(s - 1, 0), -1.0, False)]
        right = [(1.0, s + 1 if s < 3 else 3, -1.0, s == 3)]
        outcomes.append([left, right])
    return tabular_env(outcomes, [1, 0, 0, 0], max_steps=200)


def run_mcrl(*args) -> tuple[int, str, str]:
    """``(exit status, stdout, stderr)`` of ``mcrl ARGS`` run in this process through :func:`mcrl.cli.main`."""
    from mcrl.cli import main

    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        try:
            main([str(a) for a in args])
            status = 0
        except SystemExit as exit_request:
            status = exit_request.code
    return status, stdout.getvalue(), stderr.getvalue()


def mcrl_process(*args, columns: int = 120) -> subprocess.CompletedProcess:
    """``mcrl ARGS`` run in this process, as a ``CompletedProcess`` (what the subprocess tests read).

    A subprocess costs every test the interpreter, numpy and numba start-up (1-3 s); the few tests that check the
    program as a program (entry point, exit on signals, imports) still start one. ``columns`` is the terminal width
    rich lays human tables out in (``COLUMNS``, read when a console is created).
    """
    saved = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = str(columns)
    try:
        status, stdout, stderr = run_mcrl(*args)
    finally:
        if saved is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = saved
    return subprocess.CompletedProcess(["mcrl", *map(str, args)], status, stdout, stderr)


def read_terminal(controller: int) -> bytes:
    """Everything written to a pseudo-terminal (``pty.openpty()``'s controller end, whose other end the writer has
    closed); closes the controller."""
    shown = b""
    while True:
        try:
            chunk = os.read(controller, 65536)
        except OSError:  # the writer's end is closed: all was read
            break
        if not chunk:
            break
        shown += chunk
    os.close(controller)
    return shown
