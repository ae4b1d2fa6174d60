"""The racetrack of Sutton & Barto, Exercise 5.12 (2nd ed., Figure 5.5), as an exact tabular MDP.

A car sits on a cell of a grid track and has a velocity ``(v_row, v_col)``: ``v_row`` cells *up* (towards
row 0) and ``v_col`` cells *right* per step, each in ``0..4``. An action adds an increment ``(d_row, d_col)``
in ``{-1, 0, +1}^2`` to the velocity, then the car moves by the new velocity::

    v'   = clip(v + d, 0, 4)                      (d = (0, 0) with probability ``noise``)
    v'   = v        if v' == (0, 0) and the car is not on the start line
    pos' = (row - v'_row, col + v'_col)

Before the car is moved, its *projected path*, the straight segment between the centres of the old and new
cells, is checked cell by cell in the order the car passes through them (:func:`path_offsets`): the first cell
that is a finish cell ends the episode; the first cell off the track (a wall or outside the grid) is a crash,
which puts the car on a uniformly random start cell with zero velocity while the episode continues. Every step
costs ``-1``.

Action ``a`` encodes the increments as ``a = 3 * (d_row + 1) + (d_col + 1)``, so ``a = 0`` is ``(-1, -1)``,
``a = 4`` is ``(0, 0)`` and ``a = 8`` is ``(+1, +1)``.

The tracks are text transcriptions of Figure 5.5: ``'#'`` off the track, ``'.'`` track, ``'S'`` start line
(track cells on which the car may stand still), ``'F'`` finish line (the last track column next to the
figure's finish line; reaching one of its cells is crossing the line).
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np

from mcrl._core.errors import McrlInputError
from mcrl._core.rng import spawn_generators
from mcrl._core.spaces import StateSpace
from mcrl.envs._base import Environment
from mcrl.envs._tabular import TabularMDP, reachable_states
from mcrl.policies._tabular import TabularPolicy

RACETRACK_ID = "mcrl/Racetrack-v0"

TRACK_A = """\
###.............F
##..............F
##..............F
#...............F
................F
................F
..........#######
.........########
.........########
.........########
.........########
.........########
.........########
.........########
#........########
#........########
#........########
#........########
#........########
#........########
#........########
#........########
##.......########
##.......########
##.......########
##.......########
##.......########
##.......########
##.......########
###......########
###......########
###SSSSSS########
"""
"""The left track of Figure 5.5: 32 rows x 17 columns, 6 start cells, 6 finish cells."""

TRACK_B = """\
################...............F
#############..................F
############...................F
###########....................F
###########....................F
###########....................F
###########....................F
############...................F
#############..................F
##############................##
##############.............#####
##############............######
##############..........########
##############.........#########
#############..........#########
############...........#########
###########............#########
##########.............#########
#########..............#########
########...............#########
#######................#########
######.................#########
#####..................#########
####...................#########
###....................#########
##.....................#########
#......................#########
.......................#########
.......................#########
SSSSSSSSSSSSSSSSSSSSSSS#########
"""
"""The right track of Figure 5.5: 30 rows x 32 columns, 23 start cells, 9 finish cells."""

TRACKS = {"a": TRACK_A, "b": TRACK_B}
"""Track name -> text drawing: "a" is the book's left track, "b" its right track."""

MAX_SPEED = 4
N_SPEEDS = MAX_SPEED + 1
INCREMENTS = np.array([(d_row, d_col) for d_row in (-1, 0, 1) for d_col in (-1, 0, 1)], dtype=np.int64)
"""int64 ``[9, 2]``: the increments ``(d_row, d_col)`` of action ``a = 3 * (d_row + 1) + (d_col + 1)``."""
ACTION_NAMES = tuple(f"({d_row},{d_col})" for d_row, d_col in INCREMENTS)

# Kinds of move outcome.
MOVE, FINISH, CRASH = 0, 1, 2


def track_grid(track: str) -> np.ndarray:
    """The named track as a 2-D array of characters (``'#'``, ``'.'``, ``'S'``, ``'F'``), row 0 on top."""
    if not isinstance(track, str) or track not in TRACKS:
        choices = ", ".join(map(repr, TRACKS))
        raise McrlInputError(f"racetrack: unknown track {track!r}; choose one of {choices}")
    return np.array([list(line) for line in TRACKS[track].splitlines()])


def start_cells(grid: np.ndarray) -> list[tuple[int, int]]:
    """The ``(row, col)`` of every start cell, in row-major order."""
    return [(int(r), int(c)) for r, c in np.argwhere(grid == "S")]


def path_offsets(v_row: int, v_col: int) -> list[tuple[int, int]]:
    """The cells the car passes through when it moves ``v_row`` up and ``v_col`` right, in order.

    The path is the segment from the centre of the car's cell to the centre of the cell ``(-v_row, +v_col)``
    away; a cell is on the path when the segment crosses its interior. Offsets are relative to the car's
    cell, which is left out; the last one is the destination. A segment through a lattice corner passes from
    one cell to its diagonal neighbour without touching the two cells beside the corner.

    The segment ``t -> (-v_row t, v_col t)`` enters a new row at ``t = (k + 1/2) / v_row`` and a new column
    at ``t = (k + 1/2) / v_col``; between two consecutive such times it stays inside one cell, found by
    rounding its midpoint (exact rational arithmetic, so a crossing through a corner is one event).
    """
    events = {Fraction(0), Fraction(1)}
    for speed in (v_row, v_col):
        events.update(Fraction(2 * k + 1, 2 * speed) for k in range(speed))
    times = sorted(events)
    cells = []
    for t0, t1 in zip(times[:-1], times[1:], strict=True):
        t = (t0 + t1) / 2
        cell = (math.floor(-v_row * t + Fraction(1, 2)), math.floor(v_col * t + Fraction(1, 2)))
        if cell != (0, 0):
            cells.append(cell)
    return cells


PATHS = {(v_row, v_col): path_offsets(v_row, v_col) for v_row in range(N_SPEEDS) for v_col in range(N_SPEEDS)}
"""``(v_row, v_col) -> path_offsets(v_row, v_col)`` for every velocity."""


def move_outcome(grid: np.ndarray, row: int, col: int, v_row: int, v_col: int) -> tuple[int, int, int]:
    """``(kind, row', col')`` of moving from ``(row, col)`` with velocity ``(v_row, v_col)``.

    ``kind`` is ``FINISH`` (``(row', col')`` is the first finish cell on the path), ``CRASH`` (the first cell
    off the track, possibly outside the grid) or ``MOVE`` (the destination; every cell on the way is on the
    track).
    """
    n_rows, n_cols = grid.shape
    for d_row, d_col in PATHS[(v_row, v_col)]:
        r, c = row + d_row, col + d_col
        if not (0 <= r < n_rows and 0 <= c < n_cols) or grid[r, c] == "#":
            return CRASH, r, c
        if grid[r, c] == "F":
            return FINISH, r, c
    return MOVE, row - v_row, col + v_col


def next_velocity(v_row, v_col, d_row, d_col, on_start):
    """The velocity after adding ``(d_row, d_col)``: clipped to ``[0, 4]``, and kept unchanged if it would be
    ``(0, 0)`` off the start line. Works elementwise on NumPy arrays as well as on ints."""
    w_row = np.clip(v_row + d_row, 0, MAX_SPEED)
    w_col = np.clip(v_col + d_col, 0, MAX_SPEED)
    keep = (w_row == 0) & (w_col == 0) & np.logical_not(on_start)
    return np.where(keep, v_row, w_row), np.where(keep, v_col, w_col)


def racetrack_state_space(grid: np.ndarray) -> StateSpace:
    """``Tuple(Discrete(rows), Discrete(cols), Discrete(5), Discrete(5))`` named row, col, v_row, v_col."""
    n_rows, n_cols = grid.shape
    return StateSpace.tuple_of([n_rows, n_cols, N_SPEEDS, N_SPEEDS], ["row", "col", "v_row", "v_col"])


def check_noise(noise) -> float:
    if isinstance(noise, bool) or not isinstance(noise, int | float | np.integer | np.floating) \
            or not 0.0 <= float(noise) <= 1.0:
        raise McrlInputError(f"racetrack: noise must be a probability in [0, 1], got {noise!r}")
    return float(noise)


def move_table(grid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``kind, row', col'`` of :func:`move_outcome` per cell and velocity, each int64 ``[rows, cols, 5, 5]``.

    Entries for cells off the track are ``CRASH`` and never read.
    """
    shape = grid.shape + (N_SPEEDS, N_SPEEDS)
    kind, row2, col2 = np.full(shape, CRASH, np.int64), np.zeros(shape, np.int64), np.zeros(shape, np.int64)
    for row, col in np.argwhere((grid == ".") | (grid == "S")):
        for (v_row, v_col) in PATHS:
            kind[row, col, v_row, v_col], row2[row, col, v_row, v_col], col2[row, col, v_row, v_col] = \
                move_outcome(grid, int(row), int(col), v_row, v_col)
    return kind, row2, col2


def racetrack_model(track: str = "a", noise: float = 0.1) -> TabularMDP:
    """The exact model of the racetrack: model states are the observations ``(row, col, v_row, v_col)``.

    States the car can occupy are the on-track, non-finish cells with a velocity in ``[0, 4]^2`` that is not
    ``(0, 0)`` off the start line. Every other state (walls, finish cells, zero velocity off the start line)
    never occurs; it is absorbing, every action ending the episode with reward 0. The outcomes of a pair are
    the acted increment (probability ``1 - noise``) and the zero increment (``noise``), a crash spreading its
    probability evenly over the start cells; identical outcomes are merged. Exploring starts draw from the
    states reachable from the start line.
    """
    grid = track_grid(track)
    noise = check_noise(noise)
    n_rows, n_cols = grid.shape
    space = racetrack_state_space(grid)
    n_states, n_actions = space.n, len(INCREMENTS)
    row, col, v_row, v_col = space.components(np.arange(n_states))
    cell = grid[row, col]
    on_start = cell == "S"
    occupiable = (on_start | (cell == ".")) & ((v_row > 0) | (v_col > 0) | on_start)
    starts = np.array([space.index((r, c, 0, 0)) for r, c in start_cells(grid)], dtype=np.int64)
    kind_of, row_of, col_of = move_table(grid)

    # One candidate per (state, action, noise-or-not): pair index, probability, velocity after the increment.
    s = np.repeat(np.flatnonzero(occupiable), n_actions)
    a = np.tile(np.arange(n_actions), int(occupiable.sum()))
    pair = np.concatenate([s * n_actions + a] * 2)
    prob = np.concatenate([np.full(len(s), 1.0 - noise), np.full(len(s), noise)])
    d = np.concatenate([INCREMENTS[a], np.zeros((len(s), 2), np.int64)])
    s = np.concatenate([s, s])
    w_row, w_col = next_velocity(v_row[s], v_col[s], d[:, 0], d[:, 1], on_start[s])
    kind = kind_of[row[s], col[s], w_row, w_col]
    to_row, to_col = row_of[row[s], col[s], w_row, w_col], col_of[row[s], col[s], w_row, w_col]
    keep = prob > 0
    columns = (pair, prob, kind, to_row, to_col, w_row, w_col)
    pair, prob, kind, to_row, to_col, w_row, w_col = (x[keep] for x in columns)
    moved = kind != CRASH
    next_state = ((to_row * n_cols + to_col) * N_SPEEDS + w_row) * N_SPEEDS + w_col

    crash = np.flatnonzero(~moved)
    n_start = len(starts)
    pair = np.concatenate([pair[moved], np.repeat(pair[crash], n_start)])
    prob = np.concatenate([prob[moved], np.repeat(prob[crash] / n_start, n_start)])
    next_state = np.concatenate([next_state[moved], np.tile(starts, len(crash))])
    terminated = np.concatenate([kind[moved] == FINISH, np.zeros(len(crash) * n_start, bool)])
    reward = np.full(len(pair), -1.0)

    absorbing = np.flatnonzero(~occupiable)
    pair = np.concatenate([pair, (absorbing[:, None] * n_actions + np.arange(n_actions)).ravel()])
    prob = np.concatenate([prob, np.ones(len(absorbing) * n_actions)])
    next_state = np.concatenate([next_state, np.repeat(absorbing, n_actions)])
    terminated = np.concatenate([terminated, np.ones(len(absorbing) * n_actions, bool)])
    reward = np.concatenate([reward, np.zeros(len(absorbing) * n_actions)])

    pair, prob, next_state, reward, terminated = merged_outcomes(pair, prob, next_state, reward, terminated)
    offsets = np.concatenate([[0], np.cumsum(np.bincount(pair, minlength=n_states * n_actions))])
    initial_probs = np.zeros(n_states)
    initial_probs[starts] = 1.0 / n_start
    es_states = reachable_states(offsets, next_state, terminated, starts, n_actions)
    return TabularMDP(n_states, n_actions, offsets, prob, next_state, reward, terminated, initial_probs,
                      es_states, np.arange(n_states), n_states)


def merged_outcomes(pair, prob, next_state, reward, terminated):
    """The outcome columns sorted by pair, with outcomes of one pair that agree on ``(s', r, terminated)``
    merged into one whose probability is their sum."""
    order = np.lexsort((terminated, reward, next_state, pair))
    columns = (pair, prob, next_state, reward, terminated)
    pair, prob, next_state, reward, terminated = (x[order] for x in columns)
    new = np.ones(len(pair), bool)
    new[1:] = ((pair[1:] != pair[:-1]) | (next_state[1:] != next_state[:-1]) | (reward[1:] != reward[:-1])
               | (terminated[1:] != terminated[:-1]))
    first = np.flatnonzero(new)
    return pair[first], np.add.reduceat(prob, first), next_state[first], reward[first], terminated[first]


def make_racetrack(track: str = "a", noise: float = 0.1) -> Environment:
    """The racetrack of Sutton & Barto, Exercise 5.12: drive from the start line across the finish line.

    Action Space:
        ``Discrete(9)``: action ``a`` adds ``(d_row, d_col) = (a // 3 - 1, a % 3 - 1)`` to the velocity
        (``d_row`` up, ``d_col`` right); names ``"(-1,-1)"`` ... ``"(1,1)"``.

    Observation Space:
        ``Tuple(Discrete(rows), Discrete(cols), Discrete(5), Discrete(5))``: ``(row, col, v_row, v_col)``
        with row 0 at the top, ``v_row`` the speed upwards and ``v_col`` the speed to the right.

    Rewards:
        ``-1`` per step, crashes included.

    Starting State:
        A uniformly random start-line cell with velocity ``(0, 0)``.

    Episode End:
        Terminated when the projected path reaches a finish cell. A path leaving the track first is a crash:
        the car restarts on a uniformly random start cell with zero velocity and the episode goes on. Long
        episodes are cut at the default step limit of :class:`~mcrl.envs.Environment`.

    Arguments:
        track: ``"a"`` (the book's left track, 32 x 17) or ``"b"`` (its right track, 30 x 32).
        noise: probability that both velocity increments are zero whatever the action (book: 0.1).
    """
    model = racetrack_model(track, noise)
    return Environment(
        id=RACETRACK_ID,
        options={"track": track, "noise": float(noise)},
        state_space=racetrack_state_space(track_grid(track)),
        n_actions=len(INCREMENTS),
        kernel_params=model.kernel_params(),
        model=model,
        action_names=ACTION_NAMES,
    )


def racetrack_trajectory(env_or_track: Environment | str, actions_per_obs, start_cell: tuple[int, int],
                         max_steps: int = 1000, restart_seed: int | None = None) -> list[tuple[int, int]]:
    """The cells visited by a deterministic policy from one start cell, with the noise turned off.

    Args:
        env_or_track: a racetrack :class:`~mcrl.envs.Environment` or a track name.
        actions_per_obs: int ``[n_observations]``, the action taken in each observation (a
            :class:`~mcrl.TabularPolicy` is read through its greedy actions).
        start_cell: ``(row, col)`` of a start cell; the car starts there with velocity ``(0, 0)``.
        max_steps: the step limit.
        restart_seed: None: a crash ends the trajectory. An int: as in the environment, a crash puts the car
            on a start cell drawn uniformly (from this seed) with zero velocity, and the trajectory goes on.
            Optimal policies can crash on purpose: from the right end of either start line, hitting the wall
            at once and restarting is faster on average than driving from there.

    Returns:
        ``[(row_0, col_0), (row_1, col_1), ...]``, starting at ``start_cell``, one entry per step. When the
        car crosses the finish line the last entry is the finish cell its path reached. Without
        ``restart_seed`` a crash ends the list at the last position before it, as does the step limit; the
        last cell is then not ``'F'``. With it, the entry after a crash is the restart cell.
    """
    track = env_or_track.options["track"] if isinstance(env_or_track, Environment) else env_or_track
    grid = track_grid(track)
    space = racetrack_state_space(grid)
    if isinstance(actions_per_obs, TabularPolicy):
        actions_per_obs = actions_per_obs.greedy_actions()
    actions = np.asarray(actions_per_obs)
    if actions.shape != (space.n,) or not np.issubdtype(actions.dtype, np.integer) \
            or ((actions < 0) | (actions >= len(INCREMENTS))).any():
        raise McrlInputError(
            f"racetrack trajectory: actions_per_obs must be {space.n} action indices in [0, 8]")
    cell = tuple(start_cell) if isinstance(start_cell, tuple | list | np.ndarray) else (start_cell,)
    if cell not in start_cells(grid):
        raise McrlInputError(
            f"racetrack trajectory: start cell {start_cell!r} is not on the start line of track {track!r}")
    row, col = (int(x) for x in cell)
    restarts = None if restart_seed is None else spawn_generators(restart_seed, 1)[0]
    v_row, v_col = 0, 0
    path = [(row, col)]
    for _ in range(max_steps):
        d_row, d_col = INCREMENTS[actions[space.index((row, col, v_row, v_col))]]
        v_row, v_col = (int(v) for v in next_velocity(v_row, v_col, d_row, d_col, grid[row, col] == "S"))
        kind, row, col = move_outcome(grid, row, col, v_row, v_col)
        if kind == CRASH:
            if restarts is None:
                break
            starts = start_cells(grid)
            (row, col), v_row, v_col = starts[int(restarts.integers(len(starts)))], 0, 0
        path.append((row, col))
        if kind == FINISH:
            break
    return path


def render_track(track: str, path=None) -> str:
    """The track as text, one line per row; cells of ``path`` (``(row, col)`` pairs) are drawn as ``'o'``."""
    grid = track_grid(track).copy()
    n_rows, n_cols = grid.shape
    for row, col in path or ():
        if 0 <= row < n_rows and 0 <= col < n_cols:
            grid[row, col] = "o"
    return "\n".join("".join(line) for line in grid)
