"""Figures of prediction and control results, written as PNG files.

Blackjack gets the textbook's layouts (Sutton & Barto, 2nd ed.):

* Figure 5.1 for prediction: the state-value surfaces over player sum 12-21 x dealer showing A-10, one for a
  usable ace and one without, beside the exact surfaces and a heatmap of ``estimate - exact`` when the exact
  solution is given;
* Figure 5.2 for control: the greedy policy's STICK / HIT regions with the exact optimal policy's boundary
  drawn over them and the states where the two disagree marked, beside the surfaces of
  ``V*(s) = max_a Q(s, a)``.

Other environments get a chart of the values with +-2 standard-error bars against the exact values (a
heatmap when the observations form a grid: FrozenLake, CliffWalking, a 2-component ``Tuple`` space), a
learning curve, a map of the greedy actions, and for the racetrack the greedy policy's noise-free trajectories
(Exercise 5.12).

matplotlib is imported inside the functions. Figures are drawn on :class:`matplotlib.figure.Figure` objects,
whose canvas is Agg, so nothing touches pyplot's global state or needs a display.

Blackjack grids are indexed ``grid[i, j]`` with row ``i`` the player sum ``player_sums[i]`` (12..21 by
default) and column ``j`` the dealer card ``j + 1`` (1 is the ace), read from the flat observation index
``p * 22 + d * 2 + u``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mcrl._core.errors import McrlInputError
from mcrl.envs._blackjack import BLACKJACK_STATE_SPACE, is_blackjack
from mcrl.plots._figures import new_figure, output_folder, plain_text, save_figure

BLACKJACK_SIZES = BLACKJACK_STATE_SPACE.sizes
PLAYER_SUMS = np.arange(12, 22)
"""Rows of the Blackjack grids: the player sums where a decision matters (Figure 5.1)."""
DEALER_CARDS = np.arange(1, 11)
DEALER_LABELS = ("A", "2", "3", "4", "5", "6", "7", "8", "9", "10")

STICK_COLOR = "#9ecae1"
HIT_COLOR = "#fdd0a2"
MISSING_COLOR = "#d9d9d9"
BOUNDARY_COLOR = "black"
DISAGREE_COLOR = "#cb181d"
VALUE_CMAP = "coolwarm"
ERROR_CMAP = "RdBu_r"
SURFACE_ZOOM = 0.88
"""Shrinks 3-D axes inside their box so the axis labels are not clipped (layout engines ignore them)."""
ANNOTATE_MAX_CELLS = 144
"""Heatmaps with at most this many cells print each cell's value."""
CHART_MARKER_MAX_STATES = 40
"""Value charts with at most this many states draw error bars; longer ones draw a shaded band."""

ACTION_GLYPHS = {"left": "\u2190", "down": "\u2193", "right": "\u2192", "up": "\u2191",
                 "west": "\u2190", "south": "\u2193", "east": "\u2192", "north": "\u2191"}
"""Arrows for the grid-world actions; other actions are labelled by name (or index)."""


# ----------------------------------------------------------------------------------------------------------
# Blackjack grids and panels
# ----------------------------------------------------------------------------------------------------------

def blackjack_grid(values_flat, usable_ace: bool, player_sums: Sequence[int] = PLAYER_SUMS) -> np.ndarray:
    """The Blackjack table ``values_flat`` on the player-sum x dealer-card grid of Figures 5.1 and 5.2.

    Args:
        values_flat: ``[704, ...]``, one entry (or row) per flat observation ``p * 22 + d * 2 + u``.
        usable_ace: which half of the observations (``u = 1`` or ``u = 0``).
        player_sums: the rows (default 12..21).

    Returns:
        ``[len(player_sums), 10, ...]``: ``grid[i, j] = values_flat[player_sums[i] * 22 + (j + 1) * 2 + u]``.
    """
    values_flat = np.asarray(values_flat)
    n_obs = int(np.prod(BLACKJACK_SIZES))
    if values_flat.ndim < 1 or values_flat.shape[0] != n_obs:
        raise McrlInputError(f"blackjack grid: expected {n_obs} values (one per observation), got shape "
                             f"{values_flat.shape}")
    sums = np.asarray(player_sums, dtype=np.int64)
    if sums.ndim != 1 or ((sums < 0) | (sums >= BLACKJACK_SIZES[0])).any():
        raise McrlInputError(f"blackjack grid: player sums must lie in 0..{BLACKJACK_SIZES[0] - 1}")
    index = sums[:, None] * 22 + DEALER_CARDS[None, :] * 2 + int(bool(usable_ace))
    return values_flat[index]


def policy_disagreements(actions, optimal_actions, defined=None) -> np.ndarray:
    """bool ``[n_obs]``: the states whose action is not one of the optimal ones (ties count as agreement).

    Args:
        actions: int ``[n_obs]``, the action of each state (a greedy policy's).
        optimal_actions: bool ``[n_obs, n_actions]``, ``True`` where ``q*(s, a) = v*(s)``; a row with no
            optimal action (a state no policy reaches) is never counted.
        defined: bool ``[n_obs]`` or None; states outside it are never counted.
    """
    actions = np.asarray(actions, dtype=np.int64)
    optimal_actions = np.asarray(optimal_actions, dtype=bool)
    if optimal_actions.ndim != 2 or optimal_actions.shape[0] != actions.shape[0]:
        raise McrlInputError(f"policy disagreements: optimal actions of shape {optimal_actions.shape} do not "
                             f"match {actions.shape[0]} states")
    disagree = ~optimal_actions[np.arange(len(actions)), actions] & optimal_actions.any(axis=1)
    if defined is not None:
        disagree &= np.asarray(defined, dtype=bool)
    return disagree


def exact_greedy_actions(exact) -> np.ndarray:
    """int ``[n_obs]``: the exact policy's most probable action (without a policy, the lowest optimal one)."""
    policy = getattr(exact, "policy", None)
    if policy is not None:
        return np.argmax(np.asarray(policy, dtype=np.float64), axis=1)
    return np.argmax(np.asarray(exact.optimal_actions, dtype=bool), axis=1)


def boundary_segments(grid, x0: float = 0.0, y0: float = 0.0) -> np.ndarray:
    """The cell edges that separate neighbouring cells of different value.

    Cell ``grid[i, j]`` is the unit square centred on ``(x0 + j, y0 + i)``. Returns float ``[k, 2, 2]``:
    segment ``k`` runs from the point ``[k, 0]`` to ``[k, 1]`` (``(x, y)`` pairs). Used to draw the optimal
    policy's STICK / HIT boundary.
    """
    grid = np.asarray(grid)
    segments = []
    for i, j in zip(*np.nonzero(grid[:, 1:] != grid[:, :-1]), strict=True):
        x = x0 + j + 0.5
        segments.append(((x, y0 + i - 0.5), (x, y0 + i + 0.5)))
    for i, j in zip(*np.nonzero(grid[1:, :] != grid[:-1, :]), strict=True):
        y = y0 + i + 0.5
        segments.append(((x0 + j - 0.5, y), (x0 + j + 0.5, y)))
    return np.asarray(segments, dtype=np.float64).reshape(-1, 2, 2)


def plot_value_surface(ax, grid, *, title: str | None = None, zlim: tuple[float, float] = (-1.0, 1.0),
                       player_sums: Sequence[int] = PLAYER_SUMS, cmap: str = VALUE_CMAP,
                       zlabel: str = "value"):
    """Draw a Blackjack value grid as a 3-D surface, the way Figure 5.1 does, on a ``projection="3d"`` axes.

    ``grid`` is ``[len(player_sums), 10]`` (see :func:`blackjack_grid`); NaN cells (never visited) are left
    out.
    Returns the surface artist.
    """
    from matplotlib.colors import Normalize

    grid = np.asarray(grid, dtype=np.float64)
    dealer, player = np.meshgrid(DEALER_CARDS, np.asarray(player_sums))
    surface = ax.plot_surface(dealer, player, np.ma.masked_invalid(grid), cmap=cmap,
                              norm=Normalize(*zlim), rstride=1, cstride=1, linewidth=0.3,
                              edgecolor="#404040", antialiased=True)
    ax.set_xlabel("dealer showing", labelpad=2)
    ax.set_ylabel("player sum", labelpad=2)
    ax.zaxis.set_rotate_label(False)
    ax.set_zlabel(zlabel, labelpad=4, rotation=0)
    ax.set_xticks(DEALER_CARDS[::3], [DEALER_LABELS[k - 1] for k in DEALER_CARDS[::3]])
    ax.set_yticks(np.asarray(player_sums)[::3])
    ax.set_zlim(*zlim)
    ax.set_zticks([zlim[0], (zlim[0] + zlim[1]) / 2, zlim[1]])
    ax.tick_params(labelsize=7, pad=0)
    ax.view_init(elev=28, azim=-125)
    ax.set_box_aspect(None, zoom=SURFACE_ZOOM)
    if title:
        ax.set_title(title, fontsize=10)
    return surface


def plot_blackjack_policy(ax, actions_grid, *, optimal_grid=None, disagree=None, defined=None,
                          title: str | None = None, player_sums: Sequence[int] = PLAYER_SUMS,
                          legend: bool = True):
    """Draw a Blackjack policy as STICK / HIT regions over player sum x dealer showing (Figure 5.2).

    Args:
        ax: a 2-D axes.
        actions_grid: int ``[len(player_sums), 10]``, 0 stick / 1 hit (see :func:`blackjack_grid`).
        optimal_grid: int grid of the exact optimal actions, drawn as a boundary line; or None.
        disagree: bool grid of the states to mark with a cross (policy not optimal there); or None.
        defined: bool grid; cells outside it (never visited) are grey.
        title: the panel title.
        player_sums: the rows.
        legend: whether to add the legend.

    Returns:
        The cross markers' artist (its offsets are the marked cells' ``(dealer card, player sum)``), or None.
    """
    from matplotlib.collections import LineCollection
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    sums = np.asarray(player_sums)
    actions_grid = np.asarray(actions_grid)
    shown = actions_grid.astype(np.float64)
    if defined is not None:
        shown = np.where(np.asarray(defined, dtype=bool), shown, np.nan)
    cmap = ListedColormap([STICK_COLOR, HIT_COLOR]).with_extremes(bad=MISSING_COLOR)
    extent = (0.5, 10.5, sums[0] - 0.5, sums[-1] + 0.5)
    ax.imshow(np.ma.masked_invalid(shown), cmap=cmap, vmin=0, vmax=1, origin="lower", extent=extent,
              aspect="auto", interpolation="nearest")
    ax.set_xticks(DEALER_CARDS, DEALER_LABELS)
    ax.set_yticks(sums)
    ax.set_xlabel("dealer showing")
    ax.set_ylabel("player sum")
    ax.set_xticks(np.arange(0.5, 11.0), minor=True)
    ax.set_yticks(np.arange(sums[0] - 0.5, sums[-1] + 1.0), minor=True)
    ax.grid(which="minor", color="white", linewidth=0.8)
    ax.tick_params(which="minor", length=0)
    handles = [Patch(facecolor=STICK_COLOR, edgecolor="grey", label="STICK"),
               Patch(facecolor=HIT_COLOR, edgecolor="grey", label="HIT")]
    if defined is not None and not np.asarray(defined, dtype=bool).all():
        handles.append(Patch(facecolor=MISSING_COLOR, edgecolor="grey", label="not visited"))
    if optimal_grid is not None:
        segments = boundary_segments(optimal_grid, x0=1.0, y0=float(sums[0]))
        ax.add_collection(LineCollection(segments, colors=BOUNDARY_COLOR, linewidths=2.2,
                                         capstyle="projecting", gid="optimal-boundary"))
        from matplotlib.lines import Line2D

        handles.append(Line2D([], [], color=BOUNDARY_COLOR, linewidth=2.2, label="optimal boundary"))
    markers = None
    if disagree is not None:
        i, j = np.nonzero(np.asarray(disagree, dtype=bool))
        markers = ax.scatter(DEALER_CARDS[j], sums[i], marker="x", s=46, linewidths=2.0, color=DISAGREE_COLOR,
                             zorder=3, gid="disagreements")
        if len(i):
            from matplotlib.lines import Line2D

            handles.append(Line2D([], [], marker="x", linestyle="", markersize=7, markeredgewidth=2,
                                  color=DISAGREE_COLOR, label="not optimal"))
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    if legend:
        ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False,
                  borderaxespad=0.0)
    if title:
        ax.set_title(title, fontsize=10)
    return markers


def plot_heatmap(ax, grid, *, cmap: str = VALUE_CMAP, vmin: float | None = None, vmax: float | None = None,
                 x_labels: Sequence[str] | None = None, y_labels: Sequence[str] | None = None,
                 x_name: str = "", y_name: str = "", origin: str = "upper", annotate: bool | None = None,
                 fmt: str = "{:.2f}", title: str | None = None, colorbar_label: str | None = None):
    """A heatmap of ``grid[row, col]`` with a colorbar and optional per-cell numbers; NaN cells are grey.

    Returns the image artist.
    """
    grid = np.asarray(grid, dtype=np.float64)
    n_rows, n_cols = grid.shape
    finite = grid[np.isfinite(grid)]
    if vmin is None:
        vmin = float(finite.min()) if finite.size else 0.0
    if vmax is None:
        vmax = float(finite.max()) if finite.size else 1.0
    if vmax <= vmin:
        vmin, vmax = vmin - 0.5, vmax + 0.5
    import matplotlib

    colormap = matplotlib.colormaps[cmap].with_extremes(bad=MISSING_COLOR)
    image = ax.imshow(np.ma.masked_invalid(grid), cmap=colormap, vmin=vmin, vmax=vmax, origin=origin,
                      aspect="auto", interpolation="nearest")
    if annotate is None:
        annotate = grid.size <= ANNOTATE_MAX_CELLS
    if annotate:
        for (i, j), value in np.ndenumerate(grid):
            if np.isfinite(value):
                level = (value - vmin) / (vmax - vmin)
                color = "white" if abs(level - 0.5) > 0.35 else "black"
                ax.text(j, i, _cell_number(fmt, value), ha="center", va="center", fontsize=6.5, color=color)
    _label_axis(ax.set_xticks, n_cols, x_labels)
    _label_axis(ax.set_yticks, n_rows, y_labels)
    ax.set_xlabel(x_name)
    ax.set_ylabel(y_name)
    ax.tick_params(labelsize=8)
    if title:
        ax.set_title(title, fontsize=10)
    colorbar = ax.figure.colorbar(image, ax=ax, fraction=0.046, pad=0.03)
    colorbar.ax.tick_params(labelsize=7)
    if colorbar_label:
        colorbar.set_label(colorbar_label, fontsize=8)
    return image


def _cell_number(fmt: str, value: float) -> str:
    """``fmt.format(value)``, without a sign on values that round to zero (no "-0.00")."""
    text = fmt.format(value)
    return fmt.format(0.0).lstrip("+") if float(text) == 0.0 else text


def _label_axis(set_ticks, n: int, labels: Sequence[str] | None) -> None:
    if labels is None:
        step = max(1, int(np.ceil(n / 12)))
        set_ticks(np.arange(0, n, step))
    else:
        step = max(1, int(np.ceil(n / 20)))
        set_ticks(np.arange(0, n, step), [labels[k] for k in range(0, n, step)])


def plot_learning_curve(ax, result, *, optimal_start_value: float | None = None, title: str | None = None):
    """Mean return of each round of episodes against episodes played (``result.curve_*``).

    ``optimal_start_value`` (``v*`` of the start distribution) is drawn as a dashed line; it is not drawn for
    exploring starts, whose episodes do not start from that distribution.
    """
    episodes = np.asarray(result.curve_episodes)
    returns = np.asarray(result.curve_return)
    ax.plot(episodes, returns, marker="o" if len(episodes) <= 50 else None, markersize=3.5, linewidth=1.5,
            color="#2171b5", label="learner's episodes")
    if optimal_start_value is not None and np.isfinite(optimal_start_value) and result.method != "es":
        ax.axhline(optimal_start_value, color="black", linestyle="--", linewidth=1.2,
                   label=f"exact v* of the start distribution ({optimal_start_value:.4g})")
        ax.legend(fontsize=8, loc="lower right")
    ax.set_xlabel("episodes")
    behaviour = {"es": " (exploring starts)", "on-policy": " (\u03b5-greedy)",
                 "off-policy": " (behaviour policy)"}.get(result.method, "")
    ax.set_ylabel(f"mean return per round{behaviour}")
    ax.grid(alpha=0.3)
    ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4))
    ax.set_title(title or "Learning curve", fontsize=10)


# ----------------------------------------------------------------------------------------------------------
# Files
# ----------------------------------------------------------------------------------------------------------

def write_prediction_figures(env, result, out_dir, exact=None, title: str | None = None) -> list[Path]:
    """PNG figures of a :class:`~mcrl.PredictionResult`; returns the paths written.

    Blackjack: ``blackjack_values.png`` (``target="v"``, Figure 5.1's surfaces; exact surfaces and an error
    heatmap beside them if ``exact`` is given) or ``blackjack_q_<action>.png`` per action (``target="q"``).
    Other environments: ``values.png``, a heatmap when the observations form a grid, else a chart of the
    estimates with +-2 standard-error bars and the exact values.

    Args:
        env: the :class:`~mcrl.envs.Environment` the values are of.
        result: the estimates (``values`` ``[n_obs]`` or ``[n_obs, n_actions]``).
        out_dir: the directory (created if missing).
        exact: an object with ``v`` ``[n_obs]`` and ``q`` ``[n_obs, n_actions]`` (the exact values of the same
            policy), or None.
        title: the figure title; default names the env, method and number of episodes.
    """
    out = output_folder(out_dir)
    values = np.asarray(result.values, dtype=np.float64)
    se = np.asarray(result.standard_error, dtype=np.float64)
    _check_rows(values, env, "prediction values")
    exact_values = None
    if exact is not None:
        exact_values = np.asarray(exact.v if values.ndim == 1 else exact.q, dtype=np.float64)
        if exact_values.shape != values.shape:
            raise McrlInputError(f"exact values have shape {exact_values.shape}, the estimates "
                                 f"{values.shape}")
    symbol = "v" if values.ndim == 1 else "q"
    title = plain_text(title or f"{env.id}: {result.method} MC prediction of {symbol}\u03c0, "
                                f"{_episode_count(result)}")
    paths = []
    if is_blackjack(env):
        if values.ndim == 1:
            fig = blackjack_values_figure(values, se, exact_values, title)
            paths.append(save_figure(fig, out / "blackjack_values.png"))
        else:
            for a, name in enumerate(_action_names(env)):
                fig = blackjack_values_figure(values[:, a], se[:, a],
                                              None if exact_values is None else exact_values[:, a],
                                              f"{title}: action {name}", symbol=f"q\u03c0(s, {name})")
                paths.append(save_figure(fig, out / f"blackjack_q_{_file_part(name)}.png"))
        return paths
    layout = grid_layout(env)
    if layout is not None and values.ndim == 1:
        fig = grid_values_figure(layout, values, se, exact_values, title)
    else:
        fig = values_chart_figure(env, values, se, exact_values, title)
    paths.append(save_figure(fig, out / "values.png"))
    return paths


def write_control_figures(env, result, out_dir, exact=None, title: str | None = None) -> list[Path]:
    """PNG figures of a :class:`~mcrl.ControlResult`; returns the paths written.

    Always ``learning_curve.png`` (with the exact ``v*`` of the start distribution unless the method is
    exploring starts). Blackjack: ``blackjack_policy.png``, Figure 5.2's layout: the greedy policy (exact
    optimal boundary and non-optimal states marked if ``exact`` is given) beside ``max_a Q`` surfaces and the
    exact ``v*`` surfaces. Grid worlds: ``greedy_policy.png``, the greedy actions over a heatmap of
    ``max_a Q``. The racetrack: ``racetrack_trajectories.png``. Other envs with at most 60 states:
    ``greedy_policy.png``, the Q table with the greedy and optimal actions marked.

    Args:
        env: the :class:`~mcrl.envs.Environment` that was learned on.
        result: the control result (``q`` ``[n_obs, n_actions]``, ``policy``, ``visits``, learning curve).
        out_dir: the directory (created if missing).
        exact: the optimal solution (:func:`mcrl.exact.solve_optimal`: ``v`` ``[n_obs]``, ``policy``,
            ``optimal_actions`` bool ``[n_obs, n_actions]``, ``start_value``), or None.
        title: the figure title; default names the env, method and number of episodes.
    """
    out = output_folder(out_dir)
    q = np.asarray(result.q, dtype=np.float64)
    _check_rows(q, env, "control Q")
    if exact is not None and getattr(exact, "optimal_actions", None) is None:
        raise McrlInputError("control figures need the optimal solution (with optimal_actions), not a "
                             "policy's values")
    if exact is not None and np.shape(exact.optimal_actions) != q.shape:
        raise McrlInputError(f"exact optimal actions have shape {np.shape(exact.optimal_actions)}, Q has "
                             f"{q.shape}")
    title = plain_text(title or f"{env.id}: MC control ({result.method}), {_episode_count(result)}")
    v_star = learned_state_values(q, result.visits)
    actions = result.policy.greedy_actions()
    defined = np.asarray(result.policy.defined, dtype=bool)
    paths = []
    if is_blackjack(env):
        fig = blackjack_policy_figure(actions, defined, v_star, exact, title)
        paths.append(save_figure(fig, out / "blackjack_policy.png"))
    elif _is_racetrack(env):
        fig = racetrack_figure(env, result.policy, title)
        paths.append(save_figure(fig, out / "racetrack_trajectories.png"))
    elif (layout := grid_layout(env)) is not None:
        fig = grid_policy_figure(env, layout, actions, defined, v_star, exact, title)
        paths.append(save_figure(fig, out / "greedy_policy.png"))
    elif q.shape[0] <= 60:
        fig = q_table_figure(env, q, actions, defined, exact, title)
        paths.append(save_figure(fig, out / "greedy_policy.png"))
    fig = new_figure(6.4, 4.0)
    plot_learning_curve(fig.add_subplot(1, 1, 1), result,
                        optimal_start_value=None if exact is None else getattr(exact, "start_value", None))
    fig.suptitle(title, fontsize=11)
    paths.append(save_figure(fig, out / "learning_curve.png"))
    return paths


def learned_state_values(q, visits) -> np.ndarray:
    """``max_a Q(s, a)`` over the pairs that were updated; NaN for states with no updated pair. ``[n_obs]``"""
    q = np.asarray(q, dtype=np.float64)
    visited = np.asarray(visits) > 0
    best = np.where(visited, q, -np.inf).max(axis=1)
    return np.where(visited.any(axis=1), best, np.nan)


# ----------------------------------------------------------------------------------------------------------
# Blackjack figures
# ----------------------------------------------------------------------------------------------------------

ACE_ROWS = ((True, "Usable ace"), (False, "No usable ace"))


def blackjack_values_figure(values, se, exact_values, title: str, symbol: str = "v\u03c0(s)"):
    """Figure 5.1: value surfaces (rows usable ace / none); exact surfaces and ``estimate - exact`` beside."""
    if exact_values is None:
        return blackjack_surfaces_figure(values, title, symbol)
    fig = new_figure(14.0, 7.8)
    cells = fig.add_gridspec(2, 3, width_ratios=(1.25, 1.25, 1.0))
    zlim = _value_limits(values, exact_values)
    error = values - exact_values
    shown = np.abs(np.concatenate([blackjack_grid(error, True), blackjack_grid(error, False)]))
    error_limit = max(float(np.nanmax(shown)) if np.isfinite(shown).any() else 1.0, 1e-12)
    for row, (usable, label) in enumerate(ACE_ROWS):
        ax = fig.add_subplot(cells[row, 0], projection="3d")
        plot_value_surface(ax, blackjack_grid(values, usable), title=f"{label}: estimate", zlim=zlim,
                           zlabel=symbol)
        ax = fig.add_subplot(cells[row, 1], projection="3d")
        plot_value_surface(ax, blackjack_grid(exact_values, usable), title=f"{label}: exact", zlim=zlim,
                           zlabel=symbol)
        ax = fig.add_subplot(cells[row, 2])
        error_grid = blackjack_grid(error, usable)
        summary = _error_summary(error_grid, blackjack_grid(se, usable))
        plot_heatmap(ax, error_grid, cmap=ERROR_CMAP, vmin=-error_limit, vmax=error_limit,
                     x_labels=DEALER_LABELS, y_labels=[str(p) for p in PLAYER_SUMS], x_name="dealer showing",
                     y_name="player sum", origin="lower", fmt="{:+.2f}",
                     title=f"{label}: estimate \u2212 exact\n{summary}", colorbar_label="error")
    fig.suptitle(title, fontsize=12)
    return fig


def blackjack_surfaces_figure(values, title: str, symbol: str = "v\u03c0(s)"):
    """Figure 5.1 for one run: the usable-ace and no-usable-ace value surfaces side by side."""
    fig = new_figure(9.6, 4.6)
    zlim = _value_limits(values, None)
    for k, (usable, label) in enumerate(ACE_ROWS):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        plot_value_surface(ax, blackjack_grid(values, usable), title=label, zlim=zlim, zlabel=symbol)
    fig.suptitle(title, fontsize=12)
    return fig


def blackjack_policy_figure(actions, defined, v_star, exact, title: str):
    """Figure 5.2: greedy policy (rows usable ace / none) beside ``max_a Q`` surfaces and the exact ``v*``."""
    n_cols = 2 if exact is None else 3
    fig = new_figure(4.4 * n_cols + 1.4, 7.6)
    cells = fig.add_gridspec(2, n_cols, width_ratios=(1.0,) + (1.15,) * (n_cols - 1))
    exact_v = None if exact is None else np.asarray(exact.v, dtype=np.float64)
    zlim = _value_limits(v_star, exact_v)
    if exact is not None:
        optimal = np.asarray(exact.optimal_actions, dtype=bool)
        disagree = policy_disagreements(actions, optimal, defined)
        preferred = exact_greedy_actions(exact)
    for row, (usable, label) in enumerate(ACE_ROWS):
        ax = fig.add_subplot(cells[row, 0])
        panel_title = f"{label}: greedy policy"
        kwargs = {}
        if exact is not None:
            disagree_grid = blackjack_grid(disagree, usable)
            kwargs = {"optimal_grid": blackjack_grid(preferred, usable), "disagree": disagree_grid}
            panel_title += f"\n{int(disagree_grid.sum())} of {disagree_grid.size} states not optimal"
        plot_blackjack_policy(ax, blackjack_grid(actions, usable), defined=blackjack_grid(defined, usable),
                              title=panel_title, **kwargs)
        ax = fig.add_subplot(cells[row, 1], projection="3d")
        plot_value_surface(ax, blackjack_grid(v_star, usable), title=f"{label}: max\u2090 Q(s, a)", zlim=zlim,
                           zlabel="V(s)")
        if exact is not None:
            ax = fig.add_subplot(cells[row, 2], projection="3d")
            plot_value_surface(ax, blackjack_grid(exact_v, usable), title=f"{label}: exact v*", zlim=zlim,
                               zlabel="v*(s)")
    fig.suptitle(title, fontsize=12)
    return fig


def _value_limits(values, exact_values) -> tuple[float, float]:
    """z range of the Blackjack surfaces: [-1, 1], widened to the data (a natural can pay 1.5)."""
    both = [np.asarray(values, dtype=np.float64).ravel()]
    if exact_values is not None:
        both.append(np.asarray(exact_values, dtype=np.float64).ravel())
    data = np.concatenate(both)
    data = data[np.isfinite(data)]
    lo, hi = -1.0, 1.0
    if data.size:
        lo, hi = min(lo, float(data.min())), max(hi, float(data.max()))
    return lo, hi


def _error_summary(error, se) -> str:
    """``max |err|``, RMS error, and how many cells lie beyond 3 standard errors."""
    error = np.asarray(error, dtype=np.float64)
    se = np.asarray(se, dtype=np.float64)
    ok = np.isfinite(error)
    if not ok.any():
        return "no estimates"
    text = f"max |err| {np.abs(error[ok]).max():.3f}, RMS {np.sqrt(np.mean(error[ok] ** 2)):.3f}"
    with_se = ok & np.isfinite(se) & (se > 0)
    if with_se.any():
        beyond = int((np.abs(error[with_se]) > 3.0 * se[with_se]).sum())
        text += f", {beyond}/{int(with_se.sum())} beyond 3 SE"
    return text


# ----------------------------------------------------------------------------------------------------------
# Other environments
# ----------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class GridLayout:
    """How flat observations map onto a 2-D picture: ``index = row * n_cols + col``.

    Attributes:
        shape: ``(n_rows, n_cols)``.
        row_name, col_name: axis labels.
        row_labels, col_labels: tick labels.
        origin: ``"upper"`` for grid worlds (row 0 at the top), ``"lower"`` for plotted tuple components.
        cell_text: a letter per cell drawn in cells with no value (FrozenLake's holes and goal), or None.
    """

    shape: tuple[int, int]
    row_name: str
    col_name: str
    row_labels: tuple[str, ...]
    col_labels: tuple[str, ...]
    origin: str = "upper"
    cell_text: np.ndarray | None = None


def grid_layout(env) -> GridLayout | None:
    """The 2-D layout of ``env``'s observations, or None: FrozenLake, CliffWalking, or a 2-component Tuple."""
    space = env.state_space
    if space.is_tuple and len(space.sizes) == 2:
        rows, cols = space.sizes
        return GridLayout((rows, cols), space.names[0], space.names[1],
                          tuple(str(space.starts[0] + k) for k in range(rows)),
                          tuple(str(space.starts[1] + k) for k in range(cols)), origin="lower")
    if space.is_tuple:
        return None
    n = space.n
    if env.id.startswith("FrozenLake"):
        desc = _frozen_lake_map(env.options)
        if desc is not None and len(desc) * len(desc[0]) == n:
            text = np.array([list(line) for line in desc])
            return _grid_world(text.shape, np.where(np.isin(text, ["H", "G"]), text, ""))
        side = int(round(np.sqrt(n)))
        return _grid_world((side, side), None) if side * side == n else None
    if env.id.startswith("CliffWalking") and n == 48:
        text = np.full((4, 12), "", dtype=object)
        text[3, 1:-1] = "C"
        text[3, -1] = "G"
        return _grid_world((4, 12), text)
    return None


def _grid_world(shape: tuple[int, int], cell_text) -> GridLayout:
    rows, cols = shape
    return GridLayout((rows, cols), "row", "column", tuple(str(k) for k in range(rows)),
                      tuple(str(k) for k in range(cols)), "upper", cell_text)


def _frozen_lake_map(options) -> list[str] | None:
    desc = options.get("desc")
    if desc is not None:
        return ["".join(line.decode() if isinstance(line, bytes) else line) for line in
                (row if isinstance(row, str | bytes) else "".join(map(str, row)) for row in desc)]
    from gymnasium.envs.toy_text.frozen_lake import MAPS

    return MAPS.get(options.get("map_name", "4x4"))


def _is_racetrack(env) -> bool:
    from mcrl.envs._racetrack import RACETRACK_ID

    return env.id == RACETRACK_ID


def grid_values_figure(layout: GridLayout, values, se, exact_values, title: str):
    """Heatmaps of the estimates on the grid; the exact values and ``estimate - exact`` beside, if given."""
    panels = [("estimate", values)]
    if exact_values is not None:
        panels += [("exact", exact_values), ("estimate \u2212 exact", values - exact_values)]
    fig = new_figure(_grid_panel_width(layout) * len(panels), _grid_panel_height(layout))
    shared = np.concatenate([_without_map_cells(layout, p[1]).ravel() for p in panels[:2]])
    shared = shared[np.isfinite(shared)]
    vmin, vmax = (float(shared.min()), float(shared.max())) if shared.size else (0.0, 1.0)
    for k, (name, grid_values) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), k + 1)
        grid = _without_map_cells(layout, grid_values)
        if name.startswith("estimate \u2212"):
            limit = max(float(np.nanmax(np.abs(grid))) if np.isfinite(grid).any() else 1.0, 1e-12)
            summary = _error_summary(grid, _without_map_cells(layout, se))
            plot_heatmap(ax, grid, cmap=ERROR_CMAP, vmin=-limit, vmax=limit, fmt="{:+.2f}",
                         title=f"{name}\n{summary}", **_grid_axes(layout))
        else:
            plot_heatmap(ax, grid, vmin=vmin, vmax=vmax, title=name, **_grid_axes(layout))
        _draw_cell_text(ax, layout, grid)
    fig.suptitle(title, fontsize=11)
    return fig


def _grid_axes(layout: GridLayout) -> dict:
    return {"x_labels": layout.col_labels, "y_labels": layout.row_labels, "x_name": layout.col_name,
            "y_name": layout.row_name, "origin": layout.origin}


def _grid_panel_width(layout: GridLayout) -> float:
    return float(np.clip(0.42 * layout.shape[1] + 1.6, 3.6, 9.0))


def _grid_panel_height(layout: GridLayout) -> float:
    return float(np.clip(0.42 * layout.shape[0] + 1.8, 3.2, 9.0))


def _without_map_cells(layout: GridLayout, values) -> np.ndarray:
    """``values`` on the grid, NaN in the cells the map labels (holes, goal, cliff: never acted in)."""
    grid = np.asarray(values, dtype=np.float64).reshape(layout.shape)
    if layout.cell_text is None:
        return grid
    return np.where(layout.cell_text.astype(str) != "", np.nan, grid)


def _draw_cell_text(ax, layout: GridLayout, grid) -> None:
    """The map letters (hole, goal, cliff) in cells that have no value."""
    if layout.cell_text is None:
        return
    for (i, j), letter in np.ndenumerate(layout.cell_text):
        if letter and not np.isfinite(grid[i, j]):
            ax.text(j, i, letter, ha="center", va="center", fontsize=9, fontweight="bold", color="#525252")


def values_chart_figure(env, values, se, exact_values, title: str):
    """Estimates with +-2 SE against the exact values per state; a second panel of ``estimate - exact``."""
    n_panels = 1 if exact_values is None else 2
    fig = new_figure(7.2, 3.4 * n_panels + 0.6)
    labels = _state_labels(env)
    x = np.arange(values.shape[0], dtype=np.float64)
    series = [(values, se, exact_values, "")] if values.ndim == 1 else [
        (values[:, a], se[:, a], None if exact_values is None else exact_values[:, a], f" ({name})")
        for a, name in enumerate(_action_names(env))]
    ax = fig.add_subplot(n_panels, 1, 1)
    error_ax = fig.add_subplot(n_panels, 1, 2, sharex=ax) if exact_values is not None else None
    offsets = np.linspace(-0.15, 0.15, len(series)) if len(series) > 1 else [0.0]
    colors = ["C0", "C1", "C2", "C3", "C4", "C5", "C6", "C7", "C8", "C9"]
    for (est, est_se, ex, suffix), dx, color in zip(series, offsets, colors * len(series), strict=False):
        _plot_estimates(ax, x + dx, est, est_se, color, f"estimate \u00b1 2 SE{suffix}")
        if ex is not None:
            ax.plot(x + dx, ex, color=color if len(series) > 1 else "black", linestyle="--",
                    marker="s" if len(x) <= CHART_MARKER_MAX_STATES else None, markersize=6, linewidth=1.0,
                    markerfacecolor="none", label=f"exact{suffix}")
            _plot_estimates(error_ax, x + dx, est - ex, est_se, color, f"estimate \u2212 exact{suffix}")
    ax.set_ylabel("value")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    last = error_ax if error_ax is not None else ax
    if error_ax is not None:
        error_ax.axhline(0.0, color="black", linewidth=1.0)
        error_ax.set_ylabel("estimate \u2212 exact")
        error_ax.grid(alpha=0.3)
        error = values - exact_values
        error_ax.set_title(_error_summary(error, se), fontsize=9)
    if len(x) <= CHART_MARKER_MAX_STATES:
        last.set_xticks(x, labels)
    last.set_xlabel("state")
    fig.suptitle(title, fontsize=11)
    return fig


def _plot_estimates(ax, x, est, est_se, color, label) -> None:
    if len(x) <= CHART_MARKER_MAX_STATES:
        ax.errorbar(x, est, yerr=2.0 * est_se, fmt="o", color=color, markersize=4, capsize=3, label=label)
    else:
        ax.plot(x, est, color=color, linewidth=1.0, label=label)
        ax.fill_between(x, est - 2.0 * est_se, est + 2.0 * est_se, color=color, alpha=0.25, linewidth=0)


def _state_labels(env) -> list[str]:
    from mcrl.envs._random_walk import RANDOM_WALK_ID

    n = env.state_space.n
    if env.id == RANDOM_WALK_ID and n == 5:
        return [chr(ord("A") + k) for k in range(n)]
    if env.state_space.is_tuple:
        return [str(env.state_space.observation(k)) for k in range(n)] if n <= CHART_MARKER_MAX_STATES else []
    return [str(env.state_space.starts[0] + k) for k in range(n)]


def grid_policy_figure(env, layout: GridLayout, actions, defined, v_star, exact, title: str):
    """The greedy action of each cell over a heatmap of ``max_a Q``; exact ``v*`` and its actions beside."""
    panels = [("greedy policy over max\u2090 Q", v_star, actions, defined)]
    disagree = None
    if exact is not None:
        optimal = np.asarray(exact.optimal_actions, dtype=bool)
        disagree = policy_disagreements(actions, optimal, defined)
        exact_v = np.asarray(exact.v, dtype=np.float64)
        panels[0] = (panels[0][0] + f"\n{int(disagree.sum())} of {int(defined.sum())} states not optimal",
                     *panels[0][1:])
        panels.append(("optimal policy over v*", exact_v, exact_greedy_actions(exact),
                       np.isfinite(exact_v) & defined))
    fig = new_figure(_grid_panel_width(layout) * len(panels), _grid_panel_height(layout))
    glyphs = [_action_glyph(name) for name in _action_names(env)]
    for k, (name, values, acts, shown) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), k + 1)
        grid = _without_map_cells(layout, values)
        plot_heatmap(ax, grid, annotate=False, title=name, colorbar_label="value", **_grid_axes(layout))
        fontsize = float(np.clip(160.0 / max(layout.shape), 6.0, 14.0))
        for (i, j), a in np.ndenumerate(np.asarray(acts).reshape(layout.shape)):
            if np.asarray(shown).reshape(layout.shape)[i, j]:
                ax.text(j, i, glyphs[a], ha="center", va="center", fontsize=fontsize, color="black")
        if k == 0 and disagree is not None:
            i, j = np.nonzero(disagree.reshape(layout.shape))
            ax.scatter(j, i, marker="s", s=fontsize * 30, facecolors="none", edgecolors=DISAGREE_COLOR,
                       linewidths=1.8, gid="disagreements")
        _draw_cell_text(ax, layout, grid)
    fig.suptitle(title, fontsize=11)
    return fig


def q_table_figure(env, q, actions, defined, exact, title: str):
    """The Q table as a heatmap (states x actions), the greedy action boxed (red where it is not optimal)."""
    n_obs, n_actions = q.shape
    fig = new_figure(max(6.0, 1.1 * n_actions + 2.6), float(np.clip(0.28 * n_obs + 1.6, 3.2, 14.0)))
    ax = fig.add_subplot(1, 1, 1)
    labels = _state_labels(env) or [str(k) for k in range(n_obs)]
    shown_q = np.where(np.isfinite(q), q, np.nan)
    plot_heatmap(ax, shown_q, x_labels=list(_action_names(env)), y_labels=labels, x_name="action",
                 y_name="state", annotate=q.size <= ANNOTATE_MAX_CELLS, title="Q(s, a), greedy action boxed",
                 colorbar_label="Q")
    from matplotlib.patches import Rectangle

    rows = np.flatnonzero(defined)
    disagree = np.zeros(n_obs, bool)
    if exact is not None:
        disagree = policy_disagreements(actions, exact.optimal_actions, defined)
    for s in rows:
        ax.add_patch(Rectangle((actions[s] - 0.45, s - 0.45), 0.9, 0.9, fill=False, linewidth=2.0,
                               edgecolor=DISAGREE_COLOR if disagree[s] else "black"))
    if exact is not None:
        ax.set_title(f"Q(s, a), greedy action boxed\n{int(disagree.sum())} of {len(rows)} states not "
                     f"optimal (red)", fontsize=10)
    fig.suptitle(title, fontsize=11)
    return fig


def racetrack_figure(env, policy, title: str):
    """The track with the greedy policy's noise-free trajectory from every start cell (Exercise 5.12)."""
    from matplotlib.colors import ListedColormap

    from mcrl.envs._racetrack import racetrack_trajectory, start_cells, track_grid

    grid = track_grid(env.options["track"])
    code = np.select([grid == "#", grid == "S", grid == "F"], [0, 2, 3], 1)
    n_rows, n_cols = grid.shape
    width = float(np.clip(0.24 * n_cols + 2.0, 4.0, 11.0))
    fig = new_figure(width, float(np.clip(0.24 * n_rows + 1.2, 4.0, 11.0)))
    ax = fig.add_subplot(1, 1, 1)
    ax.imshow(code, cmap=ListedColormap(["#525252", "#f0f0f0", "#c7e9c0", "#fcbba1"]), vmin=0, vmax=3,
              interpolation="nearest")
    starts = start_cells(grid)
    finished = 0
    for k, cell in enumerate(starts):
        path = np.asarray(racetrack_trajectory(env, policy.greedy_actions(), cell))
        ok = grid[path[-1][0], path[-1][1]] == "F"
        finished += ok
        color = f"C{k % 10}"
        ax.plot(path[:, 1], path[:, 0], marker="o", markersize=3, linewidth=1.3, color=color,
                linestyle="-" if ok else ":")
        if not ok:
            ax.plot(path[-1, 1], path[-1, 0], marker="x", markersize=9, markeredgewidth=2.2,
                    color=DISAGREE_COLOR)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(f"greedy policy, noise off: {finished} of {len(starts)} start cells reach the finish\n"
                 f"(green: start line, red: finish line; dotted and \u00d7: crashed or stuck)", fontsize=9)
    fig.suptitle(title, fontsize=11)
    return fig


# ----------------------------------------------------------------------------------------------------------
# Helpers
# ----------------------------------------------------------------------------------------------------------

def _check_rows(table, env, what: str) -> None:
    if table.ndim not in (1, 2) or table.shape[0] != env.state_space.n:
        raise McrlInputError(f"{what} have shape {table.shape}, expected {env.state_space.n} rows for "
                             f"{env.id}")


def _episode_count(result) -> str:
    """``"N episodes"``, and how many were cut at the step limit (their returns are partial)."""
    text = f"{result.n_episodes:,} episodes"
    if result.n_truncated:
        text += f" ({result.n_truncated:,} truncated at the step limit)"
    return text


def _action_names(env) -> tuple[str, ...]:
    names = tuple(env.action_names)
    return names if len(names) == env.n_actions else tuple(str(a) for a in range(env.n_actions))


def _action_glyph(name: str) -> str:
    return ACTION_GLYPHS.get(name, name if len(name) <= 5 else name[:4])


def _file_part(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name).strip("_") or "action"
