"""What every figure shares: a matplotlib figure on an Agg canvas of its own, saving it as png, svg or pdf,
the legend under the axes, a room's axes in cells (the heat maps) or metres (the trajectories), and the
secondary axes that put cells beside metres.

matplotlib is imported by these functions, never at import; no pyplot, so drawing leaves the host's
backend as it was. :mod:`.plots` (the session figures) and :mod:`.plots_levels` (rooms with altitude
levels) draw with them.
"""

from __future__ import annotations

from pathlib import Path

DPI = 120
MAX_DRAWN_CELLS = 400     # beyond this many cells, no per-cell circles, arrows or labels


def _figure(figsize: tuple[float, float]):
    """A figure drawn by the Agg canvas it owns: no pyplot, no ``matplotlib.use``, so the backend a host
    chose (a notebook's inline one, a GUI) is never switched and no figure is kept open behind it."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig


FORMATS = ("png", "svg", "pdf")


def _save(fig, path: Path, dpi: int | None = None, fit: bool = False) -> Path:
    """Write ``fig`` in the format its suffix names (png, svg or pdf); svg keeps its text as text. ``fit``:
    the figure's own layout (no tight_layout), saved at the size of everything drawn plus a margin, so no
    title or label touches the edge."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not fit:
        fig.tight_layout()
    import matplotlib

    with matplotlib.rc_context({"svg.fonttype": "none"}):
        if fit:
            fig.savefig(path, dpi=dpi or DPI, bbox_inches="tight", pad_inches=0.2)
        else:
            fig.savefig(path, dpi=dpi or DPI)
    return path


def _legend_below(ax, ncol: int = 2, **kw):
    """The legend under the axes, where it cannot cover a reference line or a bar."""
    return ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=ncol, frameon=False, **kw)


def _cell_axes(ax, cell_size_m: float) -> None:
    """Top and right axes in cells (1-based) beside the metre axes, so the trajectory figures and the
    state-value figure share a frame: cell c's centre is at (c − 1)·cell size metres."""
    to_cell = (lambda m: m / cell_size_m + 1, lambda c: (c - 1) * cell_size_m)
    top = ax.secondary_xaxis("top", functions=to_cell)
    top.set_xlabel("cell x (East)")
    right = ax.secondary_yaxis("right", functions=to_cell)
    right.set_ylabel("cell y (North)")
    from matplotlib.ticker import MaxNLocator

    for a in (top.xaxis, right.yaxis):
        a.set_major_locator(MaxNLocator(integer=True))


def _room_axes_m(ax, grid, cell_size_m: float, pad_m: float) -> None:
    """A trajectory's x (East) and y (North) axes in metres, the room's cell centres from (0, 0) and
    ``pad_m`` beyond the outermost ones (the flat map and the 3-D view alike)."""
    ax.set_xlabel("x, East (m)")
    ax.set_ylabel("y, North (m)")
    ax.set_xlim(-pad_m, (grid.width - 1) * cell_size_m + pad_m)
    ax.set_ylim(-pad_m, (grid.height - 1) * cell_size_m + pad_m)


def _cell_map_axes(ax, grid) -> None:
    """A heat map's axes in cells: a tick at each cell (up to 20 a side), the map's edges at the outer cells'
    edges, x labelled (the y label is the caller's: of the levels' maps only the first has one)."""
    ax.set_xticks(range(1, grid.width + 1) if grid.width <= 20 else ax.get_xticks())
    ax.set_yticks(range(1, grid.height + 1) if grid.height <= 20 else ax.get_yticks())
    ax.set_xlim(0.5, grid.width + 0.5)
    ax.set_ylim(0.5, grid.height + 0.5)
    ax.set_xlabel("cell x (East)")


def _metre_axes(ax, cell_size_m: float) -> None:
    """Top and right axes in metres beside the cell axes (the inverse of :func:`_cell_axes`)."""
    to_m = (lambda c: (c - 1) * cell_size_m, lambda m: m / cell_size_m + 1)
    ax.secondary_xaxis("top", functions=to_m).set_xlabel("x, East (m)")
    ax.secondary_yaxis("right", functions=to_m).set_ylabel("y, North (m)")
