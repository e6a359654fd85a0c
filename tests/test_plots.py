"""plot: every figure is written as a real PNG from a session trained on the simulator."""

import json

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from uavq_cli.cli_analysis import register
from uavq_cli.config import SessionConfig
from uavq_cli.grid import Grid
from uavq_cli.plots import plot_steps_per_episode, plot_values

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

    code = "import sys, uavq_cli.cli_analysis; print('matplotlib' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "False"


@pytest.mark.parametrize("command", ["plot", "reproduce", "tune"])
def test_registered_on_the_uavq_app_with_help(command):
    from uavq_cli.cli import app as uavq_app

    r = runner.invoke(uavq_app, [command, "--help"])
    assert r.exit_code == 0, r.output
    assert "Usage" in r.output and len(r.output) > 300
