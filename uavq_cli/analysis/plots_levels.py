"""Figures of a room with altitude levels (``Grid(..., levels=L)``): the state values level by level with
the greedy policy, and the flown trajectory in 3-D. :func:`uavq_cli.analysis.plots.plot_session` draws
them in place of the flat room's map and heat map; like every figure here they are drawn on the figure's
own Agg canvas (:mod:`.canvas`), matplotlib imported only when one is drawn.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np

from ..grid import MOVES, Grid, cell_center_3d_m
from .canvas import DPI, MAX_DRAWN_CELLS, _cell_map_axes, _figure, _room_axes_m, _save


def plot_values_levels(q: np.ndarray, grid: Grid, path: Path, dpi: int | None = None,
                       title: str = r"State values $V(s) = \max_a Q(s, a)$ and the greedy policy, level by level") -> Path:
    """A room with levels: one heat map of V(s) per level, side by side from the lowest, on one colour
    scale; the greedy action of every updated cell drawn as an arrow (North/West/South/East), ⊙ (Up: a
    circle with a dot) or ⊗ (Down: a circle with a cross), one mark per tied best action."""
    from matplotlib.patches import Circle, Rectangle

    q = np.asarray(q, dtype=np.float64)
    v = q.max(axis=-1)                                     # (W, H, L)
    mask = np.zeros_like(v, dtype=bool)
    for o in grid.obstacles:
        mask[o[0] - 1, o[1] - 1, o[2] - 1] = True
    mask[grid.index(grid.goal)] = True
    shown = np.ma.array(v, mask=mask)
    lo, hi = (float(shown.min()), float(shown.max())) if shown.count() else (0.0, 1.0)
    n = grid.levels
    fig = _figure((3.2 * n + 1.2, 3.6))
    axes = np.atleast_1d(fig.subplots(1, n, squeeze=False)[0])
    big = grid.width * grid.height * n > MAX_DRAWN_CELLS
    im = None
    for z, ax in enumerate(axes, start=1):
        im = ax.imshow(shown[:, :, z - 1].T, origin="lower", cmap="viridis", vmin=lo, vmax=hi if hi > lo else lo + 1,
                       extent=(0.5, grid.width + 0.5, 0.5, grid.height + 0.5))
        for o in grid.obstacles:
            if o[2] == z:
                ax.add_patch(Rectangle((o[0] - 0.5, o[1] - 0.5), 1, 1, facecolor="0.25", edgecolor="0.1", hatch="//"))
        if grid.goal[2] == z:
            gx, gy = grid.goal[:2]
            ax.add_patch(Rectangle((gx - 0.5, gy - 0.5), 1, 1, facecolor="#54a24b", edgecolor="0.1"))
        for cell, label in ((grid.start, "S"), (grid.goal, "G")):
            if cell[2] == z:
                ax.text(cell[0] - 0.3, cell[1] + 0.3, label, ha="center", va="center", fontsize=12,
                        fontweight="bold", color="#f58518")
        for x in (range(1, grid.width + 1) if not big else ()):
            for y in range(1, grid.height + 1):
                c = (x, y, z)
                if c in grid.obstacles or c == grid.goal:
                    continue
                row = q[x - 1, y - 1, z - 1]
                if not row.any():
                    continue
                best = np.flatnonzero(row == row.max())
                horizontal = [int(a) for a in best if a < 4]
                if len(best) == 1 and horizontal:  # one best action: a long arrow through the centre
                    dx, dy = MOVES[horizontal[0]]
                    arrows = [(-0.2 * dx, -0.2 * dy, 0.4 * dx, 0.4 * dy)]
                else:  # ties: short arrows off the centre, pointing outwards (as policy_arrows draws them)
                    arrows = [(0.08 * MOVES[a][0], 0.08 * MOVES[a][1], 0.22 * MOVES[a][0], 0.22 * MOVES[a][1])
                              for a in horizontal]
                for x0, y0, dx, dy in arrows:
                    one = len(best) == 1
                    ax.arrow(x + x0, y + y0, dx, dy, head_width=0.15 if one else 0.11, head_length=0.12 if one else 0.09,
                             length_includes_head=True, color="white", ec="black", lw=0.5)
                for a in best:
                    if a >= 4:  # Up ⊙ / Down ⊗, beside the centre when tied with a horizontal action
                        cx, cy = (x, y) if len(best) == 1 else (x + (0.28 if a == 4 else -0.28), y - 0.28)
                        ax.add_patch(Circle((cx, cy), 0.17, facecolor="none", edgecolor="white", lw=1.4))
                        ax.plot(cx, cy, marker="." if a == 4 else "x", color="white", ms=7 if a == 4 else 6, mew=1.4)
        _cell_map_axes(ax, grid)
        ax.set_title(f"level {z}")
        if z == 1:
            ax.set_ylabel("cell y (North)")
    fig.suptitle(title + "   (⊙ Up, ⊗ Down)")
    _colour_bar_beside(fig, axes, im, r"$V(s)$ (reward units)")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    import matplotlib

    with matplotlib.rc_context({"svg.fonttype": "none"}):  # no tight_layout: the shared colour bar
        fig.savefig(path, dpi=dpi or DPI)
    return path


def _colour_bar_beside(fig, axes, im, label: str) -> None:
    """The shared colour bar right of the last map, exactly as tall as the maps: the maps are square cells
    (equal aspect), so their boxes are shorter than the space ``fig.colorbar(ax=...)`` divides, and a bar
    sized by that space stood above and below them."""
    width_in = fig.get_figwidth()
    fig.subplots_adjust(left=0.9 / width_in, right=1 - 1.25 / width_in, top=0.8, bottom=0.16, wspace=0.25)
    for ax in axes:
        ax.apply_aspect()  # each map's box as drawn
    y0 = min(ax.get_position().y0 for ax in axes)
    y1 = max(ax.get_position().y1 for ax in axes)
    x1 = max(ax.get_position().x1 for ax in axes)
    cax = fig.add_axes((x1 + 0.2 / width_in, y0, 0.15 / width_in, y1 - y0))
    fig.colorbar(im, cax=cax, label=label)


def plot_trajectory_3d(grid: Grid, cell_size_m: float, levels_m: tuple[float, float], radius_m: float,
                       xyz_m: np.ndarray, cells: Sequence, path: Path, title: str | None = None,
                       dpi: int | None = None) -> Path:
    """A room with levels: the flown path ``xyz_m`` (N, 3; z the height above the floor) in 3-D over the
    cell centres of every level (obstacles as grey squares), the visited cells ringed, start and goal
    marked. mplot3d on the module's own Agg figure."""
    from mpl_toolkits.mplot3d import Axes3D  # noqa: F401  (registers the 3-D projection)

    fig = _figure((7.5, 6.8))
    ax = fig.add_subplot(projection="3d")
    lowest, spacing = levels_m
    if grid.n_cells <= MAX_DRAWN_CELLS:
        free = [cell_center_3d_m(c, cell_size_m, lowest, spacing) for c in grid.free_cells()]
        if free:
            f = np.array(free)
            ax.scatter(f[:, 0], f[:, 1], f[:, 2], s=6, color="0.65", depthshade=False, label="cell centres")
    if grid.obstacles:
        o = np.array([cell_center_3d_m(c, cell_size_m, lowest, spacing) for c in grid.obstacles])
        ax.scatter(o[:, 0], o[:, 1], o[:, 2], marker="s", s=70, color="0.25", depthshade=False, label="obstacles")
    xyz = np.asarray(xyz_m, dtype=np.float64).reshape(-1, 3)
    if len(xyz):
        ax.plot(xyz[:, 0], xyz[:, 1], xyz[:, 2], color="#4c78a8", lw=1.8, label="flown trajectory")
        ax.scatter(*xyz[-1], marker="*", s=160, color="#e45756", depthshade=False, label="end")
    if len(cells):
        c = np.array([cell_center_3d_m(tuple(k), cell_size_m, lowest, spacing) for k in cells])
        ax.scatter(c[:, 0], c[:, 1], c[:, 2], s=90, facecolors="none", edgecolors="#f58518", linewidths=1.5,
                   depthshade=False, label=f"cells visited (sphere radius d = {radius_m:g} m)")
    for cell, label, color in ((grid.start, "S", "#4c78a8"), (grid.goal, "G", "#e45756")):
        x, y, z = cell_center_3d_m(cell, cell_size_m, lowest, spacing)
        ax.text(x, y, z + 0.15 * spacing, label, color=color, fontsize=13, fontweight="bold")
    steps = max(0, len(cells) - 1)
    ax.set_title(title or f"Trajectory of the UAV in 3-D ({steps} steps)")
    _room_axes_m(ax, grid, cell_size_m, pad_m=0.5 * cell_size_m)
    ax.set_zlabel("height above the floor (m)")
    ax.set_zlim(max(0.0, lowest - spacing), lowest + (grid.levels - 1) * spacing + spacing)
    # ticks at the cell centres only: ticks at the padded limits meet in the corner where the x and y
    # axes do (``3.5−0.5``)
    ax.set_xticks(_centre_ticks(grid.width, cell_size_m))
    ax.set_yticks(_centre_ticks(grid.height, cell_size_m))
    ax.set_zticks([lowest + k * spacing for k in range(grid.levels)] if grid.levels <= 12 else ax.get_zticks())
    ax.legend(loc="upper left", fontsize=8, frameon=False)
    return _save(fig, path, dpi)


def _centre_ticks(n: int, cell_size_m: float) -> list[float]:
    """Tick positions (m) at the centres of ``n`` cells, at most about 8 of them."""
    step = max(1, math.ceil(n / 8))
    return [k * cell_size_m for k in range(0, n, step)]

