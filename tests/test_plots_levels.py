"""The 3-D value figure's shared colour bar stands exactly beside its maps (it used to be sized by the space
`fig.colorbar(ax=...)` divides, taller than the equal-aspect maps it scales)."""

import numpy as np
import pytest
from matplotlib.figure import Figure

from uavq_cli.analysis.plots_levels import plot_values_levels
from uavq_cli.config import GridConfig


@pytest.mark.parametrize("dims", [(4, 4, 3), (6, 3, 2), (3, 6, 3)])
def test_the_colour_bar_is_as_tall_as_the_maps(tmp_path, monkeypatch, dims):
    drawn = []
    save = Figure.savefig

    def keep(fig, *a, **kw):
        drawn.append(fig)
        return save(fig, *a, **kw)

    monkeypatch.setattr(Figure, "savefig", keep)
    grid = GridConfig(width=dims[0], height=dims[1], levels=dims[2], start=(1, 1, 1), goal=dims).to_grid()
    q = np.random.default_rng(0).normal(size=(*dims, 6))
    out = plot_values_levels(q, grid, tmp_path / "values.png")
    assert out.stat().st_size > 0
    (fig,) = drawn
    renderer = fig.canvas.get_renderer()
    maps = [ax for ax in fig.axes if ax.get_title().startswith("level ")]
    (bar,) = [ax for ax in fig.axes if ax not in maps]
    assert len(maps) == dims[2]
    boxes = [ax.get_window_extent(renderer) for ax in maps]  # in pixels, as saved (aspect applied)
    bar_box = bar.get_window_extent(renderer)
    assert abs(bar_box.y0 - min(b.y0 for b in boxes)) <= 1 and abs(bar_box.y1 - max(b.y1 for b in boxes)) <= 1, \
        (bar_box, boxes)
    assert bar_box.x0 > max(b.x1 for b in boxes)  # beside the last map, not over it
    assert bar_box.x1 < fig.bbox.x1  # and inside the figure
