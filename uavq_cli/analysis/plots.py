"""PNG figures the way the paper shows them: steps per episode, distance error of flown moves, the last
episode's trajectory, state values with the greedy policy, and the PID tuning step responses.

matplotlib is imported lazily, so importing this module (or the CLI) costs nothing until a figure is
drawn; each figure is a ``matplotlib.figure.Figure`` on its own Agg canvas, never pyplot, so drawing
leaves the host's matplotlib backend (a notebook's, a GUI's) as it was. Each ``plot_*`` function takes
plain data, writes one PNG and returns its path; :func:`plot_session` draws all four session figures from
a session read with ``uavq_cli.session.open_session``. A room with levels has its own figures
(:mod:`.plots_levels`, re-exported here); what every figure shares is in :mod:`.canvas`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from ..errors import UavqError
from ..grid import MOVES, Grid, cell_center_m, room_center_m
# DPI and FORMATS are re-exported: the CLI and scripts read them here
from .canvas import (DPI, FORMATS, MAX_DRAWN_CELLS, _cell_axes, _cell_map_axes, _figure, _legend_below,
                     _metre_axes, _room_axes_m, _save)
from .plots_levels import plot_trajectory_3d, plot_values_levels

MAX_OVERLAY_MOVES = 5000  # the all-moves panel draws at most the latest this many


def plot_steps_per_episode(steps: Sequence[int], path: Path, optimal_steps: int | None = None,
                           converged_at: int | None = None, title: str = "Steps taken in each episode",
                           in_progress: tuple[int, int] | None = None, dpi: int | None = None) -> Path:
    """Bar chart of steps per episode (episode 1 first), the shortest path as a line, convergence marked.
    ``in_progress`` (episode, steps so far) is said on a chart that has no finished episode yet."""
    fig = _figure((8, 4.8))
    ax = fig.subplots()
    ep = np.arange(1, len(steps) + 1)
    ax.bar(ep, steps, width=0.8, color="#4c78a8", label="steps in episode")
    if optimal_steps is not None:
        ax.axhline(optimal_steps, color="#e45756", lw=1.5, ls="--", label=f"shortest path ({optimal_steps} steps)")
    if converged_at:
        ax.axvline(converged_at, color="#54a24b", lw=1.5, ls=":",
                   label=f"greedy policy optimal from episode {converged_at} on")
    ax.set_title(title)
    ax.set_xlabel("episode")
    ax.set_ylabel("steps (moves flown)")
    ax.set_xlim(0.3, max(len(steps), 1) + 0.7)
    if len(steps) and max(steps) > 20 * max(1, min(steps)):
        ax.set_yscale("log")
        ax.set_ylabel("steps (moves flown, log scale)")
    if not len(steps):  # nothing finished: a readable empty chart, not a y axis of 7.6–8.4 around one line
        ax.set_ylim(0, max(optimal_steps or 0, in_progress[1] if in_progress else 0, 1) * 1.5)
        ax.set_xlim(0.3, 1.7)
        ax.set_xticks([1])
        what = (f"no finished episode yet: episode {in_progress[0]} is in progress ({in_progress[1]} steps so far)"
                if in_progress else "no finished episode yet")
        ax.text(0.5, 0.5, what, transform=ax.transAxes, ha="center", va="center", fontsize=11, color="0.3")
    ax.grid(axis="y", alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        _legend_below(ax, ncol=3)
    return _save(fig, path, dpi)


def _move_error(traj: np.ndarray, target_m: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """(t_s, distance to target in m) from trajectory samples ``[[t_ms, x_mm, y_mm], ...]`` (a room with
    levels: ``[t_ms, x_mm, y_mm, z_mm]`` and a 3-D target, the distance in 3-D: the paper's sphere)."""
    t = traj[:, 0] / 1000.0
    if len(target_m) == 3 and traj.shape[1] == 4:
        d = traj[:, 1:4] / 1000.0 - np.asarray(target_m)
        return t, np.sqrt((d * d).sum(axis=1))
    err = np.hypot(traj[:, 1] / 1000.0 - target_m[0], traj[:, 2] / 1000.0 - target_m[1])
    return t, err


def plot_distance_error(moves: Sequence[tuple[np.ndarray, tuple[float, float]]],
                        last_episode: Sequence[tuple[np.ndarray, tuple[float, float]]], radius_m: float,
                        path: Path, last_episode_number: int | None = None, dpi: int | None = None) -> Path:
    """Two panels: the last episode's moves end to end (the paper's "distance error between the UAV and the
    target"), and every flown move overlaid from its start. Each move is ``(traj, target_m)`` with
    ``traj`` (N, 3) ``[t_ms, x_mm, y_mm]`` in the grid frame and ``target_m`` the target cell centre."""
    from matplotlib.collections import LineCollection

    fig = _figure((8, 7.6))
    ax1, ax2 = fig.subplots(2, 1)
    t0 = 0.0
    for i, (traj, target) in enumerate(last_episode):
        t, err = _move_error(np.asarray(traj, dtype=np.float64), target)
        ax1.plot(t0 + t, err, color="#4c78a8", lw=1.5)
        if i:
            ax1.axvline(t0, color="0.8", lw=0.8, zorder=0)
        t0 += float(t[-1]) if len(t) else 0.0
    ax1.axhline(radius_m, color="#e45756", ls="--", lw=1.2, label=f"arrival radius d = {radius_m:g} m")
    top = max([radius_m] + [float(np.max(_move_error(np.asarray(tr, dtype=np.float64), tg)[1]))
                            for tr, tg in last_episode if len(tr)])
    ax1.set_ylim(0, top * 1.3)  # headroom for the legend
    which = f"episode {last_episode_number}" if last_episode_number else "last episode"
    ax1.set_title(f"Distance error to the target cell, {which} ({len(last_episode)} moves end to end)")
    ax1.set_xlabel("time since the episode's first move (s)")
    ax1.set_ylabel("distance error (m)")
    ax1.grid(alpha=0.3)
    ax1.legend(loc="lower center", bbox_to_anchor=(0.5, 1.1), frameon=False)

    segs, t_max, e_max = [], 0.0, 0.0
    shown = moves[-MAX_OVERLAY_MOVES:]
    for traj, target in shown:
        t, err = _move_error(np.asarray(traj, dtype=np.float64), target)
        if len(t):
            segs.append(np.column_stack([t, err]))
            t_max, e_max = max(t_max, float(t[-1])), max(e_max, float(err.max()))
    if segs:
        ax2.add_collection(LineCollection(segs, colors="#4c78a8", linewidths=0.8, alpha=min(1.0, 8.0 / len(segs) + 0.05)))
    ax2.axhline(radius_m, color="#e45756", ls="--", lw=1.2, label=f"arrival radius d = {radius_m:g} m")
    ax2.set_xlim(0, max(t_max, 1e-3) * 1.02)
    ax2.set_ylim(0, max(e_max, radius_m) * 1.3)
    which = (f"every flown move ({len(segs)} moves)" if len(shown) == len(moves)
             else f"the last {len(segs)} of {len(moves)} flown moves")
    ax2.set_title(f"Distance error of {which}, from each move's start")
    ax2.set_xlabel("time since the move started (s)")
    ax2.set_ylabel("distance error (m)")
    ax2.grid(alpha=0.3)  # the same red line as above: the legend over the first panel names it for both
    return _save(fig, path, dpi)


def _draw_grid(ax, grid: Grid, cell_size_m: float, radius_m: float | None) -> None:
    """Cell circles of radius d (the paper's discrete states), obstacles, start S and goal G."""
    from matplotlib.patches import Circle, Rectangle

    if grid.width * grid.height > MAX_DRAWN_CELLS:  # a big room: obstacles as squares, no per-cell circles
        if grid.obstacles:
            o = np.array([cell_center_m(c, cell_size_m) for c in grid.obstacles])
            ax.scatter(o[:, 0], o[:, 1], marker="s", s=4, color="0.25", zorder=1)
    for x in (range(1, grid.width + 1) if grid.width * grid.height <= MAX_DRAWN_CELLS else ()):
        for y in range(1, grid.height + 1):
            cx, cy = cell_center_m((x, y), cell_size_m)
            if (x, y) in grid.obstacles:
                ax.add_patch(Rectangle((cx - cell_size_m / 2, cy - cell_size_m / 2), cell_size_m, cell_size_m,
                                       facecolor="0.25", edgecolor="0.1", hatch="//", zorder=1))
                continue
            if radius_m:
                ax.add_patch(Circle((cx, cy), radius_m, facecolor="none", edgecolor="0.7", lw=0.8, zorder=1))
            ax.plot(cx, cy, marker=".", color="0.6", ms=3, zorder=1)
    for cell, label, color in ((grid.start, "S", "#4c78a8"), (grid.goal, "G", "#e45756")):
        cx, cy = cell_center_m(cell, cell_size_m)
        ax.text(cx - 0.32 * cell_size_m, cy + 0.3 * cell_size_m, label, color=color, fontsize=14,
                fontweight="bold", ha="center", va="center", zorder=4)


def plot_trajectory(grid: Grid, cell_size_m: float, radius_m: float, xy_m: np.ndarray, cells: Sequence,
                    path: Path, episode: int | None = None, title: str | None = None, dpi: int | None = None) -> Path:
    """The flown path ``xy_m`` (N, 2) in the grid frame over the grid, with the visited cell sequence."""
    fig = _figure((6.5, 6.5))
    ax = fig.subplots()
    _draw_grid(ax, grid, cell_size_m, radius_m)
    xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
    if len(xy):
        ax.plot(xy[:, 0], xy[:, 1], color="#4c78a8", lw=1.6, label="flown trajectory", zorder=3)
        ax.plot(xy[0, 0], xy[0, 1], "o", color="#4c78a8", ms=7, zorder=3)
        ax.plot(xy[-1, 0], xy[-1, 1], "*", color="#e45756", ms=13, zorder=3, label="end")
    centres = np.array([cell_center_m(tuple(c), cell_size_m) for c in cells]) if len(cells) else np.zeros((0, 2))
    if len(centres):
        ax.plot(centres[:, 0], centres[:, 1], "o", mfc="none", mec="#f58518", ms=9, mew=1.5,
                label="cells visited", zorder=2)
    steps = max(0, len(cells) - 1)
    ax.set_title(title or f"Trajectory of the UAV, {'episode ' + str(episode) if episode else 'last episode'} "
                          f"({steps} steps)")
    _room_axes_m(ax, grid, cell_size_m, pad_m=0.6 * cell_size_m)
    ax.set_aspect("equal")
    ax.grid(alpha=0.2)
    _cell_axes(ax, cell_size_m)
    if ax.get_legend_handles_labels()[0]:
        _legend_below(ax, ncol=3)
    return _save(fig, path, dpi)


def value_image(q: np.ndarray, grid: Grid) -> np.ma.MaskedArray:
    """V(s) = maxₐ Q(s, a) as an (H, W) image, obstacles and the goal masked: the goal is terminal, its Q
    never updated, and its 0 would colour it as if it were the worst state."""
    v = np.asarray(q, dtype=np.float64).max(axis=2)
    masked = np.ma.array(v.T, mask=np.zeros_like(v.T, dtype=bool))
    for ox, oy in grid.obstacles:
        masked.mask[oy - 1, ox - 1] = True
    masked.mask[grid.goal[1] - 1, grid.goal[0] - 1] = True
    return masked


def policy_arrows(row: np.ndarray) -> list[tuple[float, float, float, float]]:
    """(x0, y0, dx, dy) offsets from a cell's centre, one arrow per best action of Q-row ``row``. A single
    best action gets a long arrow through the centre; tied ones start just off the centre and point
    outwards, so two, three or four ties read as a fork, never as an overlapping cross."""
    best = np.flatnonzero(row == row.max())
    if len(best) == 1:
        dx, dy = MOVES[int(best[0])]
        return [(-0.2 * dx, -0.2 * dy, 0.4 * dx, 0.4 * dy)]
    return [(0.08 * MOVES[int(a)][0], 0.08 * MOVES[int(a)][1], 0.22 * MOVES[int(a)][0], 0.22 * MOVES[int(a)][1])
            for a in best]


def plot_values(q: np.ndarray, grid: Grid, path: Path, title: str = r"State values $V(s) = \max_a Q(s, a)$ and the greedy policy",
                cell_size_m: float = 1.0, dpi: int | None = None) -> Path:
    """Heat map of V(s) = maxₐ Q(s, a) over cells with an arrow for every tied best action (see
    :func:`policy_arrows`); obstacles hatched, the goal its own colour, never-updated cells (all four
    Q-values 0) left without arrows."""
    from matplotlib.patches import Rectangle

    q = np.asarray(q, dtype=np.float64)
    masked = value_image(q, grid)
    fig = _figure((7.4, 6.4))
    ax = fig.subplots()
    im = ax.imshow(masked, origin="lower", cmap="viridis", extent=(0.5, grid.width + 0.5, 0.5, grid.height + 0.5))
    # the colour bar beside the map's drawn box (as tall as the map whatever the room's shape), far enough
    # right for the metre axis' ticks and label between them
    from mpl_toolkits.axes_grid1 import make_axes_locatable

    cax = make_axes_locatable(ax).append_axes("right", size=0.22, pad=0.75)
    fig.colorbar(im, cax=cax, label=r"$V(s) = \max_a Q(s, a)$  (reward units)")
    for ox, oy in grid.obstacles:
        ax.add_patch(Rectangle((ox - 0.5, oy - 0.5), 1, 1, facecolor="0.25", edgecolor="0.1", hatch="//"))
    gx, gy = grid.goal
    ax.add_patch(Rectangle((gx - 0.5, gy - 0.5), 1, 1, facecolor="#54a24b", edgecolor="0.1"))
    ax.text(gx, gy - 0.3, "goal", ha="center", va="center", fontsize=8, color="white")
    big = grid.width * grid.height > MAX_DRAWN_CELLS
    if not big:
        for x in range(1, grid.width + 1):
            for y in range(1, grid.height + 1):
                if (x, y) in grid.obstacles or (x, y) == grid.goal:
                    continue
                row = q[x - 1, y - 1]
                if not row.any():
                    continue
                arrows = policy_arrows(row)
                for x0, y0, dx, dy in arrows:
                    ax.arrow(x + x0, y + y0, dx, dy, head_width=0.15 if len(arrows) == 1 else 0.11,
                             head_length=0.12 if len(arrows) == 1 else 0.09, length_includes_head=True,
                             color="white", ec="black", lw=0.5)
                if grid.width * grid.height <= 100:
                    ax.text(x, y - 0.36, f"{row.max():.1f}", ha="center", va="center", fontsize=7, color="white")
    for cell, label in ((grid.start, "S"), (grid.goal, "G")):
        ax.text(cell[0] - 0.3, cell[1] + 0.3, label, ha="center", va="center", fontsize=13, fontweight="bold",
                color="#f58518")
    _cell_map_axes(ax, grid)
    ax.set_ylabel("cell y (North)")
    _metre_axes(ax, cell_size_m)
    ax.set_title(title, pad=28)
    return _save(fig, path, dpi, fit=True)  # tight_layout cannot place a divider's colour bar


def plot_tune(responses: Iterable, radius_m: float, path: Path) -> Path:
    """Distance error over time of each ``uavq_cli.analysis.tune.StepResponse`` in one picture."""
    fig = _figure((8, 4.5))
    ax = fig.subplots()
    colors = ("#e45756", "#4c78a8", "#54a24b", "#f58518")
    for i, r in enumerate(responses):
        ax.plot(r.t_s, r.error_m, color=colors[i % len(colors)], lw=1.8,
                label=f"{r.label}: overshoot {r.overshoot_m:.2f} m")
    ax.axhline(radius_m, color="0.3", ls="--", lw=1.2, label=f"arrival radius d = {radius_m:g} m")
    ax.set_title("Distance error between the UAV and the target cell: one move, before / after tuning")
    ax.set_xlabel("time since the move started (s)")
    ax.set_ylabel("distance error (m)")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    _legend_below(ax, ncol=2)
    return _save(fig, path)


def plot_convergence(converged_at: np.ndarray, first_optimal: np.ndarray, path: Path,
                     paper_sim: int = 39, paper_real: int = 38, title: str | None = None) -> Path:
    """Histogram over seeds of the episode from which the greedy policy stays optimal (and of the first
    episode it is optimal at all), with the paper's 39 (simulation) and 38 (drone) marked. Zeros (never)
    are left out."""
    conv = np.asarray(converged_at)
    first = np.asarray(first_optimal)
    conv, first = conv[conv > 0], first[first > 0]
    fig = _figure((8, 4.5))
    ax = fig.subplots()
    hi = int(max(conv.max() if conv.size else 1, first.max() if first.size else 1))
    bins = np.arange(0.5, hi + 1.5, 1)
    n1, _b, _p = ax.hist(first, bins=bins, color="#bab0ac", alpha=0.8, label="first optimal episode")
    n2, _b, _p = ax.hist(conv, bins=bins, color="#4c78a8", alpha=0.85,
                         label="episode it stays optimal from (converged)")
    if conv.size:
        ax.axvline(np.median(conv), color="#1f3b5c", lw=3, alpha=0.6, label=f"uavq median: {np.median(conv):g}")
    ax.axvline(paper_sim, color="#e45756", ls="--", lw=1.5, label=f"paper, simulation: {paper_sim}")
    ax.axvline(paper_real, color="#f58518", ls=":", lw=1.8, label=f"paper, drone: {paper_real}")
    ax.set_title(title or f"Episodes until the greedy policy is optimal, {len(np.asarray(converged_at))} seeds")
    ax.set_xlabel("episode")
    ax.set_ylabel("seeds")
    ax.set_ylim(0, max(1.0, float(max(n1.max(initial=0), n2.max(initial=0)))) * 1.45)  # legend headroom
    ax.grid(axis="y", alpha=0.3)
    _legend_below(ax, ncol=3, fontsize=9)
    return _save(fig, path)


def plot_session(session, out_dir: Path, on_info: Callable[[str], None] | None = None, fmt: str = "png",
                 dpi: int | None = None) -> list[Path]:
    """The session figures (``open_session`` result) into ``out_dir``; returns the paths written.

    Reads ``session.config``, ``session.q``, ``session.episodes`` and every step of ``session.read_steps()``.
    A fifth figure flies the greedy policy from the start on the simulator (never on the session's
    vehicle; nothing is written to the session); if the policy does not reach the goal yet, ``on_info``
    hears why and the figure is skipped. ``fmt``: png, svg or pdf; ``dpi`` for png (and pdf's images).
    """
    if fmt not in FORMATS:
        raise ValueError(f"format {fmt!r}: choose one of {', '.join(FORMATS)}")
    from ..backend import sim_levels_m
    from ..qlearning import convergence

    out_dir = Path(out_dir)
    cfg = session.config
    grid = cfg.grid.to_grid()
    cs, radius = cfg.grid.cell_size_m, cfg.controller.radius_m
    levels_m = sim_levels_m(cfg)
    axes = slice(1, 1 + grid.dims)  # a trajectory sample is (t_ms, x_mm, y_mm[, z_mm])
    in_3d = " in 3-D" if grid.dims == 3 else ""

    def centre(cell):
        return room_center_m(cell, cs, levels_m)

    def trajectory(xyz, cells, path, title, episode=None):
        """The room's trajectory figure: the 2-D map, or the 3-D view of a room with levels."""
        if levels_m is None:
            return plot_trajectory(grid, cs, radius, xyz, cells, path, episode, title=title, dpi=dpi)
        return plot_trajectory_3d(grid, cs, levels_m, radius, xyz, cells, path, title=title, dpi=dpi)

    episodes = list(session.episodes)
    steps = [e.steps for e in episodes]
    _first, conv = convergence([e.greedy_optimal for e in episodes])

    moves, by_episode = [], {}
    for rec in session.read_steps():
        if not rec.trajectory:
            continue
        move = (np.asarray(rec.trajectory, dtype=np.float64), centre(rec.s2))
        moves.append(move)
        by_episode.setdefault(rec.episode, []).append((rec, move))
    last_ep = max(by_episode) if by_episode else None
    last = by_episode.get(last_ep, []) if last_ep is not None else []

    ext = f".{fmt}"
    ip = (session.episode, session.k) if session.k else None
    shortest = grid.shortest_path_steps(dist=session.distances)
    paths = [plot_steps_per_episode(steps, out_dir / f"steps_per_episode{ext}", shortest, conv,
                                    in_progress=ip, dpi=dpi)]
    paths.append(plot_distance_error(moves, [m for _r, m in last], radius, out_dir / f"distance_error{ext}",
                                     last_ep, dpi=dpi))
    xyz = np.concatenate([m[0][:, axes] / 1000.0 for _r, m in last]) if last else np.zeros((0, grid.dims))
    cells = ([last[0][0].s] + [r.s2 for r, _m in last]) if last else []
    in_progress = last_ep is not None and last_ep not in {e.episode for e in episodes}
    title = (f"Trajectory of the UAV{in_3d}, episode {last_ep} ({len(last)} steps"
             f"{', in progress' if in_progress else ''})") if last_ep is not None else None
    paths.append(trajectory(xyz, cells, out_dir / f"trajectory_last_episode{ext}", title, last_ep))
    q = np.asarray(session.q)
    paths.append(plot_values(q, grid, out_dir / f"state_values{ext}", cell_size_m=cs, dpi=dpi) if levels_m is None
                 else plot_values_levels(q, grid, out_dir / f"state_values{ext}", dpi=dpi))
    policy = _policy_flight(session)
    if isinstance(policy, str):
        if on_info is not None:
            on_info(f"no greedy-policy figure: {policy}")
    else:
        xyz = np.concatenate([np.asarray(t, dtype=np.float64)[:, axes] / 1000.0 for t in policy.trajectories])
        paths.append(trajectory(xyz, policy.cells, out_dir / f"trajectory_greedy_policy{ext}",
                                f"Greedy policy flown on the simulator{in_3d} ({len(policy.actions)} steps, "
                                f"shortest {shortest})"))
    return paths


def _policy_flight(session):
    """The greedy policy flown from the start on a simulator built from the session's config, or the
    reason it cannot be (a string)."""
    from ..backend import make_backend
    from ..errors import UavqError
    from ..training import fly_policy

    cfg = session.config
    try:  # the session's own simulator, built the one way backends are (its grid refuses obstacle cells)
        with make_backend(cfg, backend="sim") as backend:
            return fly_policy(session, backend, tuple(cfg.grid.start))
    except UavqError as exc:
        return str(exc)


__all__ = ["plot_steps_per_episode", "plot_distance_error", "plot_trajectory", "plot_values", "plot_tune",
           "plot_convergence", "plot_session", "plot_values_levels", "plot_trajectory_3d", "NothingToPlot"]


class NothingToPlot(UavqError):
    """The session has no committed steps to draw."""

    exit_code = 2
