"""The racetrack (Sutton & Barto Exercise 5.12): tracks, hand-computed transitions, an independent
re-derivation of the dynamics, and an exact check of value iteration against breadth-first search."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from mcrl._core.errors import McrlInputError
from mcrl.envs._racetrack import (
    ACTION_NAMES,
    INCREMENTS,
    RACETRACK_ID,
    TRACKS,
    make_racetrack,
    path_offsets,
    racetrack_model,
    racetrack_trajectory,
    render_track,
    track_grid,
)
from mcrl.envs._rollouts import simulate
from mcrl.policies._tabular import TabularPolicy, deterministic_policy, uniform_policy
from twins.tabular import reachable_states_reference


def action(d_row: int, d_col: int) -> int:
    return 3 * (d_row + 1) + (d_col + 1)


def state(grid: np.ndarray, row: int, col: int, v_row: int, v_col: int) -> int:
    return ((row * grid.shape[1] + col) * 5 + v_row) * 5 + v_col


def outcome_table(model, s: int, a: int) -> dict[tuple[int, bool], float]:
    """``{(s', terminated): p}`` of one pair; every reward is checked to be -1."""
    k = model.outcomes(s, a)
    assert (model.reward[k] == -1.0).all()
    return {(int(s2), bool(done)): float(p)
            for s2, done, p in zip(model.next_state[k], model.terminated[k], model.prob[k], strict=True)}


@pytest.fixture(scope="module")
def model_a():
    return racetrack_model("a", 0.1)


@pytest.fixture(scope="module")
def model_b():
    return racetrack_model("b", 0.1)


# --- the tracks ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("track, shape, start_row, finish_rows, n_track", [
    ("a", (32, 17), 31, range(0, 6), 298),
    ("b", (30, 32), 29, range(0, 9), 515),
])
def test_tracks_have_the_shape_of_figure_5_5(track, shape, start_row, finish_rows, n_track):
    grid = track_grid(track)
    assert grid.shape == shape
    assert set(np.unique(grid)) == {"#", ".", "S", "F"}
    start = np.argwhere(grid == "S")
    finish = np.argwhere(grid == "F")
    assert (start[:, 0] == start_row).all() and len(start) == {"a": 6, "b": 23}[track]
    assert (finish[:, 1] == shape[1] - 1).all() and sorted(finish[:, 0]) == list(finish_rows)
    assert (grid != "#").sum() == n_track
    for line in grid:  # each row of the figure's track is one unbroken run of cells
        on = np.flatnonzero(line != "#")
        assert len(on) and on[-1] - on[0] + 1 == len(on)


def test_left_track_landmarks_of_the_figure():
    grid = track_grid("a")
    assert "".join(grid[31]) == "###SSSSSS########"  # start line: columns 3..8
    assert "".join(grid[6]) == "..........#######"  # the one-cell step at the inner corner
    assert "".join(grid[0]) == "###.............F"


def test_unknown_track_and_bad_noise_are_one_line_errors():
    for kwargs in ({"track": "c"}, {"noise": 1.5}, {"noise": -0.1}, {"noise": "0.1"}, {"noise": True}):
        with pytest.raises(McrlInputError) as info:
            make_racetrack(**kwargs)
        assert "\n" not in str(info.value) and ("track" in str(info.value) or "noise" in str(info.value))


# --- paths and hand-computed transitions --------------------------------------------------------------------

def test_path_offsets_by_hand():
    # up 2, right 1: the segment enters row -1 at t=1/4, column 1 at t=1/2, row -2 at t=3/4
    assert path_offsets(2, 1) == [(-1, 0), (-1, 1), (-2, 1)]
    assert path_offsets(1, 1) == [(-1, 1)]  # through the corner, not beside it
    assert path_offsets(0, 3) == [(0, 1), (0, 2), (0, 3)]
    assert path_offsets(0, 0) == []


def test_accelerating_off_the_start_line(model_a):
    g = track_grid("a")
    got = outcome_table(model_a, state(g, 31, 3, 0, 0), action(1, 0))
    assert got == pytest.approx({(state(g, 30, 3, 1, 0), False): 0.9, (state(g, 31, 3, 0, 0), False): 0.1})


def test_moving_diagonally_with_noise(model_a):
    g = track_grid("a")
    # (20, 4), velocity (1, 1), action (+1, +1): velocity (2, 2) lands on (18, 6); noise: (1, 1) -> (19, 5)
    got = outcome_table(model_a, state(g, 20, 4, 1, 1), action(1, 1))
    assert got == pytest.approx({(state(g, 18, 6, 2, 2), False): 0.9, (state(g, 19, 5, 1, 1), False): 0.1})


def test_crash_sends_the_car_to_the_start_line_with_zero_velocity(model_a):
    g = track_grid("a")
    # from the right end of the start line, moving right hits the wall at (31, 9); the noisy outcome (standing
    # still) coincides with one of the six restarts
    got = outcome_table(model_a, state(g, 31, 8, 0, 0), action(0, 1))
    expected = {(state(g, 31, c, 0, 0), False): 0.9 / 6 for c in range(3, 9)}
    expected[(state(g, 31, 8, 0, 0), False)] += 0.1
    assert got == pytest.approx(expected)


def test_crash_when_the_path_leaves_the_track_although_the_destination_is_on_it(model_b):
    g = track_grid("b")
    # (13, 22) with velocity (3, 4) would land on track at (10, 26), but its first step is the wall (13, 23)
    assert g[10, 26] == "." and g[13, 23] == "#"
    got = outcome_table(model_b, state(g, 13, 22, 3, 4), action(0, 0))
    assert got == pytest.approx({(state(g, 29, c, 0, 0), False): 1 / 23 for c in range(23)})


def test_crossing_the_finish_line_terminates(model_a):
    g = track_grid("a")
    # (2, 13) moving right: velocity (0, 4) or, with noise, (0, 3); both paths reach the finish cell (2, 16)
    got = outcome_table(model_a, state(g, 2, 13, 0, 3), action(0, 1))
    assert got == pytest.approx({(state(g, 2, 16, 0, 4), True): 0.9, (state(g, 2, 16, 0, 3), True): 0.1})


def test_a_diagonal_move_through_a_corner_misses_the_wall_beside_it(model_a):
    g = track_grid("a")
    assert g[7, 9] == "#" and g[6, 9] == "."
    got = outcome_table(model_a, state(g, 7, 8, 1, 1), action(0, 0))
    assert got == pytest.approx({(state(g, 6, 9, 1, 1), False): 1.0})


def test_velocity_cannot_become_zero_off_the_start_line(model_a):
    g = track_grid("a")
    # (20, 4) with velocity (1, 0), action (-1, 0): (0, 0) is not allowed here, so the velocity stays (1, 0)
    got = outcome_table(model_a, state(g, 20, 4, 1, 0), action(-1, 0))
    assert got == pytest.approx({(state(g, 19, 4, 1, 0), False): 1.0})
    # on the start line the car may stop
    got = outcome_table(model_a, state(g, 31, 4, 0, 1), action(0, -1))
    assert got == pytest.approx({(state(g, 31, 4, 0, 0), False): 0.9, (state(g, 31, 5, 0, 1), False): 0.1})


def test_velocity_is_clipped_to_0_4(model_a):
    g = track_grid("a")
    got = outcome_table(model_a, state(g, 31, 3, 0, 0), action(-1, -1))  # clipped to (0, 0): stays
    assert got == pytest.approx({(state(g, 31, 3, 0, 0), False): 1.0})
    got = outcome_table(model_a, state(g, 25, 3, 4, 0), action(1, 0))  # (5, 0) clipped to (4, 0)
    assert got == pytest.approx({(state(g, 21, 3, 4, 0), False): 1.0})


@pytest.mark.parametrize("noise", [0.0, 0.37, 1.0])
def test_noise_outcome_has_probability_noise(noise):
    model = racetrack_model("a", noise)
    g = track_grid("a")
    got = outcome_table(model, state(g, 20, 4, 1, 1), action(1, 1))
    expected = {(state(g, 18, 6, 2, 2), False): 1 - noise, (state(g, 19, 5, 1, 1), False): noise}
    assert got == pytest.approx({k: p for k, p in expected.items() if p > 0})


# --- the whole table ----------------------------------------------------------------------------------------

def occupiable(grid: np.ndarray, row: int, col: int, v_row: int, v_col: int) -> bool:
    return grid[row, col] in ".S" and (v_row + v_col > 0 or grid[row, col] == "S")


@pytest.mark.parametrize("track", ["a", "b"])
def test_outcomes_are_distributions_and_impossible_states_are_absorbing(track, model_a, model_b):
    model = {"a": model_a, "b": model_b}[track]
    g = track_grid(track)
    assert model.n_states == g.shape[0] * g.shape[1] * 25 and model.n_actions == 9
    pair_sums = np.add.reduceat(model.prob, model.offsets[:-1])
    assert np.allclose(pair_sums, 1.0) and (model.prob > 0).all()
    assert ((model.next_state >= 0) & (model.next_state < model.n_states)).all()
    rows, cols, v_rows, v_cols = np.unravel_index(np.arange(model.n_states), g.shape + (5, 5))
    live = np.array([occupiable(g, *x) for x in zip(rows, cols, v_rows, v_cols, strict=True)])
    pair_live = np.repeat(live, 9)
    outcome_live = np.repeat(pair_live, np.diff(model.offsets))
    assert (model.reward[outcome_live] == -1.0).all()
    dead = ~outcome_live
    assert (model.reward[dead] == 0.0).all() and model.terminated[dead].all()
    assert (model.prob[dead] == 1.0).all()
    # a car never rests on a finish cell, off the track, or still away from the start line
    assert live[model.next_state[outcome_live & ~model.terminated]].all()
    assert (g[rows[model.next_state[model.terminated & outcome_live]],
              cols[model.next_state[model.terminated & outcome_live]]] == "F").all()
    start = [state(g, r, c, 0, 0) for r, c in np.argwhere(g == "S")]
    assert np.flatnonzero(model.initial_probs).tolist() == start
    assert np.allclose(model.initial_probs[start], 1 / len(start))
    assert live[model.es_states].all() and set(start) <= set(model.es_states.tolist())
    if track == "a":  # the vectorised search finds the same states as the tabular module's plain one
        expected = reachable_states_reference(model.offsets, model.next_state, model.terminated,
                                              model.initial_probs, 9)
        np.testing.assert_array_equal(model.es_states, expected)


def sampled_path(v_row: int, v_col: int, n: int = 1024) -> list[tuple[int, int]]:
    """The path by sampling the segment at ``t = (j + 1/2) / n``: these points never lie on a cell boundary
    (``v t`` is never a half-integer for speeds <= 4), and every cell crossed is crossed over a stretch of
    ``t`` longer than 1/32, so no cell is missed."""
    t = (np.arange(n) + 0.5) / n
    cells = np.stack([np.floor(-v_row * t + 0.5), np.floor(v_col * t + 0.5)], axis=1).astype(int)
    path = []
    for cell in map(tuple, cells):
        if cell != (0, 0) and (not path or path[-1] != cell):
            path.append(cell)
    return path


SAMPLED_PATHS = {(vr, vc): sampled_path(vr, vc) for vr in range(5) for vc in range(5)}


def move_reference(grid, row, col, v_row, v_col, d_row, d_col):
    """``("move"|"finish", row', col', v_row', v_col')`` or ``("crash",)``: the book's rule, plainly."""
    w_row, w_col = min(max(v_row + d_row, 0), 4), min(max(v_col + d_col, 0), 4)
    if w_row == 0 and w_col == 0 and grid[row, col] != "S":
        w_row, w_col = v_row, v_col
    for dr, dc in SAMPLED_PATHS[(w_row, w_col)]:
        r, c = row + dr, col + dc
        if r < 0 or c < 0 or r >= grid.shape[0] or c >= grid.shape[1] or grid[r, c] == "#":
            return ("crash",)
        if grid[r, c] == "F":
            return ("finish", r, c, w_row, w_col)
    return ("move", row - w_row, col + w_col, w_row, w_col)


def outcomes_reference(grid, noise, row, col, v_row, v_col, a):
    starts = np.argwhere(grid == "S")
    table: dict[tuple[int, bool], float] = {}
    for (d_row, d_col), p in (((INCREMENTS[a][0], INCREMENTS[a][1]), 1 - noise), ((0, 0), noise)):
        if p == 0:
            continue
        result = move_reference(grid, row, col, v_row, v_col, int(d_row), int(d_col))
        if result[0] == "crash":
            targets = [((state(grid, r, c, 0, 0), False), p / len(starts)) for r, c in starts]
        else:
            targets = [((state(grid, *result[1:]), result[0] == "finish"), p)]
        for key, q in targets:
            table[key] = table.get(key, 0.0) + q
    return table


@pytest.mark.parametrize("track", ["a", "b"])
def test_model_agrees_with_a_plain_reimplementation(track, model_a, model_b):
    model = {"a": model_a, "b": model_b}[track]
    g = track_grid(track)
    cells = np.argwhere(g != "#")
    rng = np.random.default_rng(5)
    checked = 0
    for row, col in cells[rng.permutation(len(cells))[:120]]:
        for v_row in range(5):
            for v_col in range(5):
                if not occupiable(g, row, col, v_row, v_col):
                    continue
                s = state(g, row, col, v_row, v_col)
                for a in range(9):
                    expected = outcomes_reference(g, 0.1, row, col, v_row, v_col, a)
                    assert outcome_table(model, s, a) == pytest.approx(expected), (row, col, v_row, v_col, a)
                    checked += 1
    assert checked > 10_000


# --- exact answer: value iteration against breadth-first search ---------------------------------------------

def value_iteration(model, tolerance: float = 1e-10, max_sweeps: int = 5000) -> np.ndarray:
    """``V(s) = max_a sum_k p_k (r_k + [not terminated_k] V(s'_k))`` (gamma = 1), swept from ``V = 0``."""
    v = np.zeros(model.n_states)
    for _ in range(max_sweeps):
        backup = model.prob * (model.reward + np.where(model.terminated, 0.0, v[model.next_state]))
        q = np.add.reduceat(backup, model.offsets[:-1]).reshape(model.n_states, model.n_actions)
        v_new = q.max(axis=1)
        if np.abs(v_new - v).max() < tolerance:
            return v_new
        v = v_new
    raise AssertionError("value iteration did not converge")


def steps_to(grid, event: str) -> dict[tuple, int]:
    """Fewest steps from each occupiable state to a step ending in ``event`` ("finish" or "crash"), moving
    without crashing before it: breadth-first search backwards from the states that can do it in one step."""
    predecessors: dict[tuple, list[tuple]] = {}
    distance: dict[tuple, int] = {}
    frontier = deque()
    for row, col in np.argwhere(grid != "#"):
        for v_row in range(5):
            for v_col in range(5):
                s = (int(row), int(col), v_row, v_col)
                if not occupiable(grid, *s):
                    continue
                for a in range(9):
                    result = move_reference(grid, *s, int(INCREMENTS[a][0]), int(INCREMENTS[a][1]))
                    if result[0] == event and s not in distance:
                        distance[s] = 1
                        frontier.append(s)
                    elif result[0] == "move":
                        predecessors.setdefault(result[1:], []).append(s)
    while frontier:
        s = frontier.popleft()
        for p in predecessors.get(s, ()):
            if p not in distance:
                distance[p] = distance[s] + 1
                frontier.append(p)
    return distance


@pytest.mark.parametrize("track", ["a", "b"])
def test_value_iteration_without_noise_gives_the_bfs_minimum_time(track):
    model = racetrack_model(track, 0.0)
    g = track_grid(track)
    v = value_iteration(model)
    starts = [(int(r), int(c), 0, 0) for r, c in np.argwhere(g == "S")]
    finish, crash = steps_to(g, "finish"), steps_to(g, "crash")
    d = np.array([finish[s] for s in starts], float)
    k = np.array([crash.get(s, np.inf) for s in starts], float)
    # From a start cell the fastest plan either drives to the finish (d steps) or crashes after k steps and
    # restarts, costing k + m with m the mean optimal time over the start cells: m = mean(min(d, k + m)).
    m = d.mean()
    for _ in range(10_000):
        m_next = np.minimum(d, k + m).mean()
        if abs(m_next - m) < 1e-13:
            break
        m = m_next
    expected = np.minimum(d, k + m)
    drive = d < k + m
    # both kinds of start occur: from the right end of either start line a deliberate crash pays off
    assert drive.any() and (d > k + m).any()
    got = -v[[state(g, *s) for s in starts]]
    np.testing.assert_allclose(got, expected, atol=1e-8)
    np.testing.assert_array_equal(np.round(got[drive], 8), d[drive])  # the BFS shortest path, in whole steps

    # the greedy policy drives across the line in exactly d steps, or crashes after exactly k steps
    actions = greedy_actions(model, v)
    for s, steps, steps_to_crash, drives in zip(starts, d, k, drive, strict=True):
        path = racetrack_trajectory(track, actions, s[:2])
        if drives:
            assert len(path) == steps + 1 and g[path[-1]] == "F"
        else:
            assert len(path) == steps_to_crash and g[path[-1]] != "F"
            path = racetrack_trajectory(track, actions, s[:2], restart_seed=3)
            assert g[path[-1]] == "F" and g[path[int(steps_to_crash)]] == "S"


def greedy_actions(model, v: np.ndarray) -> np.ndarray:
    backup = model.prob * (model.reward + np.where(model.terminated, 0.0, v[model.next_state]))
    q = np.add.reduceat(backup, model.offsets[:-1]).reshape(model.n_states, model.n_actions)
    return np.argmax(q, axis=1)


# --- environment, simulation, trajectories, drawing ---------------------------------------------------------

def test_environment_fields():
    env = make_racetrack("b", 0.25)
    assert env.id == RACETRACK_ID == "mcrl/Racetrack-v0"
    assert env.options == {"track": "b", "noise": 0.25}
    assert env.n_actions == 9 and env.gymnasium_factory is None and env.model is not None
    assert env.state_space.sizes == (30, 32, 5, 5)
    assert env.state_space.names == ("row", "col", "v_row", "v_col")
    assert env.action_names[0] == "(-1,-1)" and env.action_names[4] == "(0,0)"
    assert env.action_names[8] == "(1,1)"
    assert ACTION_NAMES[action(1, -1)] == "(1,-1)" and tuple(INCREMENTS[action(-1, 1)]) == (-1, 1)
    assert env.state_space.index((12, 20, 3, 1)) == state(track_grid("b"), 12, 20, 3, 1)
    assert env.model.kernel_params().n_actions == 9


def test_simulation_is_deterministic_and_follows_the_model():
    env = make_racetrack("a", 0.1)
    policy = uniform_policy(env.state_space, env.n_actions)
    first = simulate(env, policy, 40, seed=11, max_steps=400)
    again = simulate(env, policy, 40, seed=11, max_steps=400)
    other = simulate(env, policy, 40, seed=12, max_steps=400)
    for name in ("offsets", "state", "action", "reward", "terminated", "truncated"):
        np.testing.assert_array_equal(getattr(first, name), getattr(again, name))
    assert not np.array_equal(first.state, other.state)
    model = env.model
    for i in range(first.n_episodes):
        lo, hi = first.offsets[i], first.offsets[i + 1]
        assert first.state[lo] in np.flatnonzero(model.initial_probs)
        for t in range(lo, hi):
            k = model.outcomes(int(first.state[t]), int(first.action[t]))
            if t + 1 < hi:
                assert ((model.next_state[k] == first.state[t + 1]) & ~model.terminated[k]).any()
            elif first.terminated[t]:
                assert model.terminated[k].any()
    assert (first.reward == -1.0).all() and first.terminated.any()


def test_trajectory_of_flooring_it_upwards_ends_at_the_crash():
    env = make_racetrack("a")
    policy = deterministic_policy(env.state_space, np.full(env.state_space.n, action(1, 0)), 9)
    assert isinstance(policy, TabularPolicy)
    # velocity up 1, 2, 3, 4, 4, ...: rows 31, 30, 28, 25, 21, 17, 13, 9, 5, 1, then the path leaves the grid
    path = racetrack_trajectory(env, policy, (31, 3))
    assert path == [(31, 3), (30, 3), (28, 3), (25, 3), (21, 3), (17, 3), (13, 3), (9, 3), (5, 3), (1, 3)]


def test_trajectory_rejects_bad_input():
    actions = np.zeros(32 * 17 * 25, np.int64)
    with pytest.raises(McrlInputError, match="start line"):
        racetrack_trajectory("a", actions, (30, 3))
    with pytest.raises(McrlInputError, match="actions_per_obs"):
        racetrack_trajectory("a", actions[:-1], (31, 3))
    with pytest.raises(McrlInputError, match="unknown track"):
        racetrack_trajectory("z", actions, (31, 3))


def test_render_track_draws_the_track_and_the_path():
    assert render_track("b") == TRACKS["b"].rstrip("\n")
    lines = render_track("a", [(31, 3), (30, 3), (28, 4), (40, 40)]).splitlines()
    assert lines[31] == "###oSSSSS########" and lines[30][3] == "o" and lines[28][4] == "o"
    assert len(lines) == 32 and sum(line.count("o") for line in lines) == 3
