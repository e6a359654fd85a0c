"""plot: every figure is written as a real PNG from a session trained on the simulator."""

import json

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from uavq_cli.cli.analysis import register
from uavq_cli.config import SessionConfig
from uavq_cli.grid import Grid
from uavq_cli.analysis.plots import plot_steps_per_episode, plot_values

runner = CliRunner()
PNG = b"\x89PNG\r\n\x1a\n"
FIGURES = ("steps_per_episode.png", "distance_error.png", "trajectory_last_episode.png", "state_values.png")


def app() -> typer.Typer:
    a = typer.Typer()
    register(a)
    return a


def is_png(path) -> bool:
    data = path.read_bytes()
    return len(data) > 1000 and data[:8] == PNG


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from uavq_cli.session import create_session, open_for_training
    from uavq_cli.sim import SimBackend
    from uavq_cli.training import train

    root = tmp_path_factory.mktemp("sessions")
    cfg = SessionConfig.model_validate({"grid": {"obstacles": [(3, 3)]}, "learning": {"seed": 4}})
    create_session(root, "demo", cfg)
    with open_for_training(root, "demo") as s:
        train(s, SimBackend(cfg.sim, cfg.controller, cfg.grid.cell_size_m, 4), episodes=40)
    young = cfg.model_copy(update={"learning": cfg.learning.model_copy(update={"seed": 0})})
    create_session(root, "young", young)
    with open_for_training(root, "young") as s:
        train(s, SimBackend(cfg.sim, cfg.controller, cfg.grid.cell_size_m, 0), episodes=1)
    create_session(root, "empty", cfg)
    return root


def test_plot_writes_every_figure_into_the_session(trained):
    r = runner.invoke(app(), ["plot", "demo", "--sessions-dir", str(trained)])
    assert r.exit_code == 0, r.output
    for name in FIGURES + ("trajectory_greedy_policy.png",):
        path = trained / "demo" / "figures" / name
        assert is_png(path), name
        assert str(path) in r.output.replace("\n", "")


def test_a_policy_that_does_not_reach_the_goal_is_said_and_skipped(trained):
    r = runner.invoke(app(), ["plot", "young", "--sessions-dir", str(trained), "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    assert len(d["files"]) == 4 and "no greedy-policy figure" in d["notes"][0]
    assert not (trained / "young" / "figures" / "trajectory_greedy_policy.png").exists()


def test_the_policy_figure_flies_on_the_sessions_own_simulator(trained, monkeypatch):
    """The greedy-policy figure's simulator is the one make_backend builds for the session, with its grid,
    so a move into an obstacle cell is refused there as in training (before issue 21, plots built its own
    SimBackend without the grid). The demo room has an obstacle at 3,3."""
    import uavq_cli.sim as sim

    built = []
    real = sim.SimBackend.__init__

    def spy(self, *args, **kwargs):
        real(self, *args, **kwargs)
        built.append(self)

    monkeypatch.setattr(sim.SimBackend, "__init__", spy)
    r = runner.invoke(app(), ["plot", "demo", "--sessions-dir", str(trained), "--json"])
    assert r.exit_code == 0, r.output
    assert len(built) == 1 and built[0].grid is not None and not built[0].grid.is_free((3, 3))


def test_plot_out_and_json(trained, tmp_path):
    out = tmp_path / "figs"
    r = runner.invoke(app(), ["plot", "demo", "--sessions-dir", str(trained), "--out", str(out), "--json"])
    assert r.exit_code == 0, r.output
    files = json.loads(r.output)["files"]
    assert sorted(p.split("/")[-1] for p in files) == sorted(FIGURES + ("trajectory_greedy_policy.png",))
    assert all(is_png(out / n) for n in FIGURES)


@pytest.mark.parametrize("args,msg", [(["nope"], "no session"), (["empty"], "no steps yet"),
                                      (["../x"], "not a session name")])
def test_bad_input_is_one_line_exit_2(trained, args, msg):
    r = runner.invoke(app(), ["plot", *args, "--sessions-dir", str(trained)])
    assert r.exit_code == 2, r.output
    assert len(r.output.strip().splitlines()) == 1 and msg in r.output


def test_out_is_a_file(trained, tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    r = runner.invoke(app(), ["plot", "demo", "--sessions-dir", str(trained), "--out", str(f)])
    assert r.exit_code == 2 and "not a folder" in r.output


def test_plain_data_figures(tmp_path):
    g = Grid(4, 3, (1, 1), (4, 3), frozenset({(2, 2)}))
    q = np.random.default_rng(0).normal(size=(4, 3, 4))
    q[0, 0] = 0.0  # never updated: no arrows
    assert is_png(plot_values(q, g, tmp_path / "v.png"))
    assert is_png(plot_steps_per_episode([300, 40, 8, 8], tmp_path / "s.png", optimal_steps=5, converged_at=3))
    assert is_png(plot_steps_per_episode([], tmp_path / "e.png"))


def test_cli_import_does_not_load_matplotlib():
    import subprocess
    import sys

    code = "import sys, uavq_cli.cli.analysis; print('matplotlib' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "False"


def test_drawing_leaves_the_hosts_matplotlib_backend_alone(tmp_path):
    """A notebook or GUI user's backend stays theirs: figures draw on their own Agg canvas, never through
    pyplot, and no figure is left open in pyplot's registry."""
    import subprocess
    import sys

    code = ("import sys, matplotlib\n"
            "matplotlib.use('svg')\n"
            "import matplotlib.pyplot as plt\n"
            "from uavq_cli.analysis.plots import plot_steps_per_episode\n"
            f"plot_steps_per_episode([9, 8], {str(tmp_path / 's.png')!r}, optimal_steps=8)\n"
            "print(matplotlib.get_backend(), plt.get_fignums())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["svg", "[]"]
    assert is_png(tmp_path / "s.png")
    code = ("import sys\nfrom uavq_cli.analysis.plots import plot_values\nfrom uavq_cli.grid import Grid\n"
            "import numpy as np\n"
            f"plot_values(np.ones((3, 3, 4)), Grid(3, 3, (1, 1), (3, 3)), {str(tmp_path / 'v.png')!r})\n"
            "print('matplotlib.pyplot' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True).stdout.strip() == "False"


@pytest.mark.parametrize("command", ["plot", "reproduce", "tune"])
def test_registered_on_the_uavq_app_with_help(command):
    from uavq_cli.cli import app as uavq_app

    r = runner.invoke(uavq_app, [command, "--help"])
    assert r.exit_code == 0, r.output
    assert "Usage" in r.output and len(r.output) > 300


def test_tied_best_actions_fork_outwards_instead_of_crossing():
    from uavq_cli.grid import MOVES
    from uavq_cli.analysis.plots import policy_arrows

    (one,) = policy_arrows(np.array([0.0, 2.0, 1.0, -1.0]))  # a single best action: one arrow through the centre
    assert one[0] * one[2] < 0 and abs(one[2]) + abs(one[3]) > 0.3
    tied = policy_arrows(np.array([1.0, 1.0, 1.0, 1.0]))
    assert len(tied) == 4
    for (x0, y0, dx, dy), a in zip(tied, range(4)):
        mx, my = MOVES[a]
        assert x0 * mx + y0 * my > 0 and dx * mx + dy * my > 0  # starts off-centre, points away from it
        assert (x0 + dx) * mx + (y0 + dy) * my > 0              # so no two arrows share a point


def test_the_goal_is_not_coloured_as_the_worst_state():
    from uavq_cli.analysis.plots import value_image

    g = Grid(3, 3, (1, 1), (3, 3), frozenset({(2, 2)}))
    q = np.full((3, 3, 4), 5.0)
    img = value_image(q, g)
    assert img.mask[2, 2] and img.mask[1, 1] and not img.mask[0, 0]
    assert img.min() == 5.0  # the goal's untouched 0 is out of the colour scale


def _svg_text(path):
    return path.read_text()


def test_trajectory_and_value_figures_show_metres_and_cells(trained, tmp_path):
    out = tmp_path / "svg"
    r = runner.invoke(app(), ["plot", "demo", "--sessions-dir", str(trained), "--out", str(out), "--format", "svg"])
    assert r.exit_code == 0, r.output
    for name in ("trajectory_last_episode.svg", "state_values.svg", "trajectory_greedy_policy.svg"):
        text = _svg_text(out / name)
        assert "x, East (m)" in text and "cell x (East)" in text, name
        assert text.lstrip().startswith("<?xml")


def test_legends_sit_outside_the_axes(monkeypatch, tmp_path):
    import uavq_cli.analysis.plots as plots

    figs = []
    real = plots._save
    monkeypatch.setattr(plots, "_save", lambda fig, path, dpi=None: (figs.append(fig), fig.canvas.draw(),
                                                                     _check(fig), real(fig, path, dpi))[-1])
    plots.plot_steps_per_episode([30, 12, 8, 8, 8], tmp_path / "s.png", optimal_steps=8, converged_at=3)
    plots.plot_convergence(np.array([39, 40, 38]), np.array([28, 30, 20]), tmp_path / "c.png")
    assert len(figs) == 2


def _check(fig):
    renderer = fig.canvas.get_renderer()
    for ax in fig.axes:
        leg = ax.get_legend()
        if leg is None:
            continue
        a, b = ax.get_window_extent(renderer), leg.get_window_extent(renderer)
        assert b.y1 <= a.y0 + 1 or b.y0 >= a.y1 - 1, (a, b)  # wholly below (or above) the plotting area


def test_a_session_with_only_an_episode_in_progress_gets_a_readable_chart(tmp_path):
    from uavq_cli.session import create_session, open_for_training, open_session
    from uavq_cli.sim import SimBackend
    from uavq_cli.training import train

    cfg = SessionConfig()
    create_session(tmp_path, "ip", cfg)
    with open_for_training(tmp_path, "ip") as s:
        train(s, SimBackend(cfg.sim, cfg.controller, 1.0, 0), episodes=1, max_steps=12)
    r = runner.invoke(app(), ["plot", "ip", "--sessions-dir", str(tmp_path), "--out", str(tmp_path / "f"),
                              "--format", "svg"])
    assert r.exit_code == 0, r.output
    text = _svg_text(tmp_path / "f" / "steps_per_episode.svg")
    assert "no finished episode yet: episode 1 is in progress (12 steps so far)" in text
    assert open_session(tmp_path, "ip").k == 12


def test_format_pdf_and_dpi(trained, tmp_path):
    import struct

    r = runner.invoke(app(), ["plot", "demo", "--sessions-dir", str(trained), "--out", str(tmp_path / "p"),
                              "--format", "pdf"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "p" / "state_values.pdf").read_bytes()[:5] == b"%PDF-"
    sizes = {}
    for dpi in ("60", "240"):
        r = runner.invoke(app(), ["plot", "demo", "--sessions-dir", str(trained), "--out", str(tmp_path / dpi),
                                  "--dpi", dpi])
        assert r.exit_code == 0, r.output
        sizes[dpi] = struct.unpack(">II", (tmp_path / dpi / "state_values.png").read_bytes()[16:24])
    assert sizes["240"][0] > 3 * sizes["60"][0]
    r = runner.invoke(app(), ["plot", "demo", "--sessions-dir", str(trained), "--format", "gif"])
    assert r.exit_code == 2 and "--format 'gif'" in r.output


def _capture(monkeypatch):
    """Keep every figure a plot function saves, then save it as usual."""
    import uavq_cli.analysis.plots as plots
    import uavq_cli.analysis.plots_levels as plots_levels

    figs = []
    real = plots._save

    def keep(fig, path, dpi=None, **kw):
        figs.append(fig)
        return real(fig, path, dpi, **kw)

    for module in (plots, plots_levels):  # each module saves through the name it imported
        monkeypatch.setattr(module, "_save", keep)
    return figs


def _q_for(grid) -> np.ndarray:
    q = np.zeros((grid.width, grid.height, 4))
    for x in range(grid.width):
        for y in range(grid.height):
            q[x, y, 0] = x + y - 5.0  # some spread of values, every cell updated
    return q


@pytest.mark.parametrize("size", [(5, 5), (8, 6)])
def test_state_values_colour_bar_matches_the_map_and_hides_no_label(monkeypatch, tmp_path, size):
    import matplotlib.image

    figs = _capture(monkeypatch)
    grid = Grid(size[0], size[1], (1, 1), size)
    path = plot_values(_q_for(grid), grid, tmp_path / "v.png")
    (fig,) = figs
    fig.canvas.draw()  # again: saving drew it at the file's dpi and bounding box
    r = fig.canvas.get_renderer()
    ax = fig.axes[0]
    cbar = ax.images[0].colorbar.ax
    m, c = ax.get_window_extent(r), cbar.get_window_extent(r)
    assert abs(c.height - m.height) <= 0.02 * m.height, (c, m)  # as tall as the map, in any room's shape
    right = [a for a in ax.child_axes if a.get_ylabel() == "y, North (m)"]
    assert right
    for child in right:  # the metre axis' label and ticks sit clear of the colour bar
        box = child.yaxis.get_tightbbox(r)
        assert box.x1 <= c.x0, (box, c)
    img = matplotlib.image.imread(path)
    edge = np.concatenate([img[:4].reshape(-1, img.shape[2]), img[:, -4:].reshape(-1, img.shape[2])])
    assert (edge[:, :3] > 0.99).all()  # nothing touches the top or right edge (the title did)


def test_distance_error_names_the_radius_once(monkeypatch, tmp_path):
    from uavq_cli.analysis.plots import plot_distance_error

    figs = _capture(monkeypatch)
    traj = np.array([[0, 0, 0], [500, 500, 0], [1000, 800, 0]], dtype=float)
    plot_distance_error([(traj, (1.0, 0.0))] * 3, [(traj, (1.0, 0.0))], 0.3, tmp_path / "d.png")
    (fig,) = figs
    legends = [a.get_legend() for a in fig.axes if a.get_legend() is not None] + list(fig.legends)
    assert len(legends) == 1


def test_3d_trajectory_tick_labels_do_not_collide(monkeypatch, tmp_path):
    from uavq_cli.analysis.plots import plot_trajectory_3d
    from uavq_cli.grid import Grid

    figs = _capture(monkeypatch)
    grid = Grid(4, 4, (1, 1, 1), (4, 4, 3), frozenset(), 3)
    xyz = np.array([[0, 0, 1.0], [1, 0, 1.0], [1, 1, 1.5], [3, 3, 2.0]])
    plot_trajectory_3d(grid, 1.0, (1.0, 0.5), 0.3, xyz, [(1, 1, 1), (2, 1, 1), (2, 2, 2), (4, 4, 3)], tmp_path / "t.png")
    (fig,) = figs
    ax = fig.axes[0]
    # mplot3d places its tick labels while drawing, so their extents cannot be read back: check the cause
    # instead. Ticks at the padded limits (-0.5 and 3.5 m) meet where the x and y axes share a corner
    # (``3.5−0.5``); ticks at the cell centres, a half cell inside the limits, cannot.
    for ticks, (lo, hi) in ((ax.get_xticks(), ax.get_xlim()), (ax.get_yticks(), ax.get_ylim())):
        shown = [t for t in ticks if lo - 1e-9 <= t <= hi + 1e-9]
        assert len(shown) >= 3 and all(lo + 0.25 <= t <= hi - 0.25 for t in shown), (shown, lo, hi)
