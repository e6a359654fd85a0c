"""Rooms with altitude levels (``uavq init --grid 4x4x3``): cells (x, y, z), Up and Down beside the four
horizontal actions, every move flown in 3-D under the PID with the arrival sphere of radius d, the
session's journal, resume, inspection commands and one-line errors. The 2-D room is the other tests'."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from conftest import assert_one_line_error, assert_same_state, load, make_session, state_of, train_here

from uavq_cli.config import ControllerConfig, SessionConfig, SimConfig, build_config
from uavq_cli.errors import InvalidConfig
from uavq_cli.grid import DOWN, EAST, NORTH, UP, Grid, parse_cell
from uavq_cli.qlearning import choose_action, greedy_is_optimal, new_q_table
from uavq_cli.sim import SimBackend

ROOM = {"width": 4, "height": 4, "levels": 3, "start": [1, 1, 1], "goal": [4, 4, 3]}


def _room(**grid):
    return {"grid": {**ROOM, **grid}}


# -- the room ------------------------------------------------------------------------------------------

def test_up_and_down_change_the_level_and_the_floor_and_ceiling_hold_the_uav_in_place():
    g = Grid(4, 4, (1, 1, 1), (4, 4, 3), frozenset({(2, 1, 2)}), 3)
    assert g.step((1, 1, 1), UP) == (1, 1, 2)
    assert g.step((1, 1, 2), DOWN) == (1, 1, 1)
    assert g.step((1, 1, 1), DOWN) == (1, 1, 1)      # the floor
    assert g.step((1, 1, 3), UP) == (1, 1, 3)        # the ceiling
    assert g.step((1, 1, 2), EAST) == (1, 1, 2)      # an obstacle at this level only
    assert g.step((1, 1, 1), EAST) == (2, 1, 1)
    assert g.step((4, 4, 3), NORTH) == (4, 4, 3)     # a wall
    assert g.shortest_path_steps() == 8
    assert g.distances_to_goal().shape == (4, 4, 3)
    path = g.path((1, 1, 1), (4, 4, 3))
    assert len(path) == 9 and path[0] == (1, 1, 1) and path[-1] == (4, 4, 3)
    assert len(g.free_cells()) == 4 * 4 * 3 - 1


def test_a_level_can_be_walled_off_and_the_goal_reached_only_by_climbing():
    # level 1 is split by a wall of obstacles at x = 2: the way round is over it, on level 2
    wall = frozenset((2, y, 1) for y in range(1, 5))
    g = Grid(3, 4, (1, 1, 1), (3, 1, 1), wall, 2)
    assert g.shortest_path_steps() == 4  # Up, East, East, Down
    assert Grid(3, 4, (1, 1), (3, 1), frozenset((2, y) for y in range(1, 5))).shortest_path_steps() is None


def test_exploration_draws_over_six_actions_in_3d_and_four_in_2d():
    assert choose_action([0.0] * 6, 1.0, 0.0, 0.99) == 5
    assert choose_action([0.0] * 4, 1.0, 0.0, 0.99) == 3
    assert choose_action(np.zeros(6), 1.0, 0.0, 0.70) == 4  # int(0.7 * 6)
    assert new_q_table(4, 4, 3).shape == (4, 4, 3, 6) and new_q_table(5, 5).shape == (5, 5, 4)


def test_greedy_optimality_in_3d():
    g = Grid(2, 1, (1, 1, 1), (2, 1, 2), frozenset(), 2)
    q = new_q_table(2, 1, 2)
    dist = g.distances_to_goal()
    q[0, 0, 0, UP] = 1.0
    q[0, 0, 1, EAST] = 1.0
    assert greedy_is_optimal(q, g, dist)
    q[0, 0, 1, DOWN] = 1.0  # a tie with a wrong action
    assert not greedy_is_optimal(q, g, dist)


def test_parse_cell_in_3d():
    assert parse_cell("1, 2,3", 3) == (1, 2, 3)
    with pytest.raises(ValueError, match="X,Y,Z"):
        parse_cell("1,2", 3)
    with pytest.raises(ValueError):
        parse_cell("1,2,3")  # a 2-D room's cell has two coordinates


# -- the configuration -------------------------------------------------------------------------------

def test_a_2d_config_json_has_no_level_keys_and_a_3d_one_has_them():
    two = SessionConfig().model_dump(mode="json")["grid"]
    assert list(two) == ["width", "height", "start", "goal", "obstacles", "cell_size_m", "altitude_m"]
    three = build_config(_room()).model_dump(mode="json")["grid"]
    assert three["levels"] == 3 and three["start"] == [1, 1, 1]
    assert {"level_spacing_m", "floor_m", "ceiling_m"} <= set(three)


@pytest.mark.parametrize("grid,words", [
    ({"start": [1, 1]}, "not a cell of the 4x4x3 grid"),
    ({"goal": [4, 4, 4]}, "outside the 4x4x3 grid"),
    ({"obstacles": [[2, 2]]}, "not a cell"),
    ({"floor_m": 1.5}, "below the safe floor"),
    ({"level_spacing_m": 2.0}, "not below the ceiling"),
    ({"ceiling_m": 3.2}, "above the ceiling"),  # the top level (3 m) + the 0.5 m fence margin
])
def test_bad_3d_rooms_are_refused(grid, words):
    with pytest.raises(InvalidConfig, match=words):
        build_config(_room(**grid))


def test_the_levels_fly_at_the_lowest_altitude_plus_the_spacing():
    g = build_config(_room(altitude_m=0.8, level_spacing_m=0.6)).grid
    assert [g.level_altitude_m(z) for z in (1, 2, 3)] == pytest.approx([0.8, 1.4, 2.0])


# -- flying ------------------------------------------------------------------------------------------

def _sim3(**ctl):
    return SimBackend(SimConfig(), ControllerConfig(**ctl), 1.0, seed=0, grid=Grid(4, 4, (1, 1, 1), (4, 4, 3),
                      frozenset(), 3), levels_m=(1.0, 0.5))


def test_a_level_change_climbs_and_descends_under_the_pid_and_arrives_inside_the_sphere():
    be = _sim3()
    be.begin((1, 1, 1), None)
    up = be.fly_move((1, 1, 2), (1, 0))
    z = [s[3] for s in up.trajectory]
    assert z[0] == 1000 and max(z) >= 1200 and len(up.trajectory[0]) == 4
    ex, ey, ez = (up.end_pos_m[0] - 0.0, up.end_pos_m[1] - 0.0, up.end_pos_m[2] - 1.5)
    assert math.sqrt(ex * ex + ey * ey + ez * ez) <= 0.3
    assert up.flight_time_s > 0.5  # flown under the lagged response, not teleported
    down = be.fly_move((1, 1, 1), (1, 1))
    assert min(s[3] for s in down.trajectory) <= 1300 and abs(down.end_pos_m[2] - 1.0) <= 0.3


def test_arrival_is_a_sphere_not_a_circle():
    # a tiny radius and a long dwell: a move that ended inside the horizontal circle but not the sphere would
    # stop with the vertical error left; it must not
    be = _sim3(radius_m=0.05)
    be.begin((1, 1, 1), None)
    m = be.fly_move((2, 1, 2), (1, 0))
    assert math.dist(m.end_pos_m, (1.0, 0.0, 1.5)) <= 0.05


def test_noise_and_gusts_are_seeded_in_3d():
    def fly(seed):
        be = SimBackend(SimConfig(gust_std_mps=0.05, noise_std_m=0.02), ControllerConfig(), 1.0, seed=seed,
                        levels_m=(1.0, 0.5))
        be.begin((1, 1, 1), None)
        return be.fly_move((1, 1, 2), (1, 0)).trajectory
    assert fly(3) == fly(3) and fly(3) != fly(4)


# -- sessions ----------------------------------------------------------------------------------------

def test_training_writes_3_element_cells_and_positions_and_resumes_exactly(root):
    make_session(root, name="ref", learning={"seed": 2}, **_room())
    ref, _ = train_here(root, "ref", episodes=3)
    make_session(root, learning={"seed": 2}, **_room())
    train_here(root, "s", max_steps=17)           # a battery's worth, mid-episode
    train_here(root, "s", max_steps=40, checkpoint="never")  # journal only: the next load replays it
    train_here(root, "s", episodes=3 - len(load(root, "s").episodes))
    assert (root / "s" / "journal.jsonl").read_bytes() == (root / "ref" / "journal.jsonl").read_bytes()
    assert_same_state(state_of(load(root, "s")), ref)
    first = json.loads((root / "ref" / "journal.jsonl").read_text().splitlines()[1].split(" ", 1)[1])
    assert len(first["s"]) == len(first["s2"]) == len(first["pos_m"]) == len(first["vel_mps"]) == 3
    assert set(first["traj"]) == {"t_ms", "x_mm", "y_mm", "z_mm"}
    st = json.loads((root / "ref" / "state.json").read_text())
    assert len(st["cell"]) == 3 and np.load(root / "ref" / st["q_file"]).shape == (4, 4, 3, 6)


def test_a_4x4x3_room_converges_to_the_8_move_optimum(root):
    from uavq_cli.backend import make_backend
    from uavq_cli.session import open_for_training
    from uavq_cli.training import converged_for, fly_policy, train

    make_session(root, **_room())
    with open_for_training(root, "s") as s:
        r = train(s, make_backend(s.config), episodes=400, callback=converged_for(10))
        assert str(r.stopped) == "converged" and s.greedy_optimal_now()
    s = load(root, "s")
    flight = fly_policy(s, make_backend(s.config), (1, 1, 1))
    assert len(flight.actions) == 8 and flight.cells[-1] == (4, 4, 3)
    assert {UP} & set(flight.actions)  # it climbs two levels on the way


def test_check_and_rebuild_a_3d_session(root, cli):
    make_session(root, **_room())
    train_here(root, "s", episodes=2)
    assert cli("check", "s").exit_code == 0
    before = state_of(load(root, "s"))
    (root / "s" / "state.json").unlink()
    assert cli("rebuild", "s").exit_code == 0
    assert_same_state(state_of(load(root, "s")), before)


def test_a_3d_snapshot_with_a_2_element_cell_is_damage(root, cli):
    make_session(root, **_room())
    st = json.loads((root / "s" / "state.json").read_text())
    st["cell"] = [1, 1]
    st.pop("state_sha256")
    (root / "s" / "state.json").write_text(json.dumps(st))
    assert_one_line_error(cli("status", "s"), code=None, contains="three numbers")


# -- the CLI -----------------------------------------------------------------------------------------

def test_init_train_status_show_q_history_and_fly_policy_in_3d(root, cli):
    r = cli("init", "r", "--grid", "4x4x3", "--start", "1,1,1", "--goal", "4,4,3", "--level-spacing", "0.8")
    assert r.exit_code == 0, r.output
    assert "grid 4x4x3, start 1,1,1, goal 4,4,3" in r.output and "1, 1.8, 2.6 m" in r.output
    assert cli("train-episode", "r", "--until-converged", "--quiet").exit_code == 0
    st = cli("status", "r")
    assert "4x4x3, start 1,1,1" in st.output and "OPTIMAL (8 steps" in st.output
    d = json.loads(cli("status", "r", "--json").stdout)
    assert d["grid"]["levels"] == 3 and d["current_cell"] == [1, 1, 1]
    pol = cli("show-q", "r", "--format", "policy")
    assert "level 1" in pol.output and "level 3" in pol.output and "⊙" in pol.output
    q = json.loads(cli("show-q", "r", "--format", "json").stdout)
    assert q["actions"][4:] == ["Up", "Down"] and len(q["q"]["1,1,1"]) == 6 and len(q["q"]) == 48
    csv_head = cli("show-q", "r", "--format", "csv").stdout.splitlines()[0]
    assert csv_head == "x,y,z,North,West,South,East,Up,Down"
    hist = cli("history", "r").stdout.splitlines()
    assert hist[0].split(",")[:5] == ["episode", "k", "x", "y", "z"] and hist[0].endswith("end_z_m")
    fly = cli("fly-policy", "r", "--from", "1,1,1")
    assert fly.exit_code == 0 and "8 steps (shortest 8)" in fly.output


@pytest.mark.parametrize("args,words", [
    (["--grid", "4x4x3", "--start", "1,1"], "--start '1,1' is not a cell of a room with levels"),
    (["--grid", "4x4x3", "--goal", "4,4,4"], "outside the 4x4x3 grid"),
    (["--grid", "4x4x3", "--obstacle", "9,9,9"], "outside the 4x4x3 grid"),
    (["--grid", "4x4x0"], "--grid 4x4x0"),
    (["--grid", "4x4xa"], "WIDTHxHEIGHTxLEVELS"),
    (["--grid", "4x4", "--level-spacing", "1"], "--level-spacing is for a room with levels"),
    (["--grid", "4x4x3", "--floor", "2"], "below the safe floor"),
    (["--grid", "4x4x3", "--level-spacing", "-1"], "--level-spacing"),
    (["--grid", "4x4x3", "--ceiling", "3.2"], "above the ceiling"),
    (["--grid", "4x4", "--start", "1,1,1"], "--start"),
])
def test_bad_3d_init_options_are_one_line_errors(cli, args, words):
    assert_one_line_error(cli("init", "x", *args), code=2, contains=words)


def test_fly_policy_from_a_2_element_cell_in_a_3d_room_is_refused(root, cli):
    make_session(root, **_room())
    assert_one_line_error(cli("fly-policy", "s", "--from", "2,2"), code=2, contains="X,Y,Z")
    assert_one_line_error(cli("fly-policy", "s", "--from", "2,2,9"), code=2, contains="not a free cell")


# -- reproduce and planning --------------------------------------------------------------------------

@pytest.mark.parametrize("planning", [None, {"mode": "dyna", "steps": 5}, {"mode": "sweep", "steps": 3},
                                      {"mode": "rmax", "steps": 0}])
def test_reproduce_makes_exactly_a_3d_sessions_decisions(root, planning):
    from uavq_cli.analysis.reproduce import run_seeds

    extra = {} if planning is None else {"planning": planning}
    episodes = 4
    grid = build_config(_room()).grid.to_grid()
    kw = {} if planning is None else {"planning": planning["mode"], "planning_steps": planning["steps"]}
    runs = run_seeds(grid, [0, 1, 2], episodes=episodes, **kw)
    assert runs.q.shape == (3, 4, 4, 3, 6)
    for i, seed in enumerate((0, 1, 2)):
        make_session(root, name=f"s{seed}", learning={"seed": seed}, **_room(), **extra)
        train_here(root, f"s{seed}", episodes=episodes)
        s = load(root, f"s{seed}")
        assert np.array_equal(runs.q[i], s.q)  # bit for bit
        assert runs.steps[i].tolist() == [e.steps for e in s.episodes]
        assert runs.optimal[i].tolist() == [e.greedy_optimal for e in s.episodes]


def test_reproduce_cli_in_3d(cli):
    r = cli("reproduce", "--grid", "4x4x3", "--start", "1,1,1", "--goal", "4,4,3", "--seeds", "20", "--json")
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["optimal_steps"] == 8 and d["seeds_converged"] > 0
    assert_one_line_error(cli("reproduce", "--grid", "4x4x3", "--start", "1,1"), code=2, contains="X,Y,Z")


# -- figures -----------------------------------------------------------------------------------------

def test_plot_draws_the_levels_and_a_3d_trajectory(root, cli):
    make_session(root, learning={"seed": 1}, **_room(obstacles=[[2, 2, 2]]))
    assert cli("train-episode", "s", "--until-converged", "--quiet").exit_code == 0
    r = cli("plot", "s", "--format", "svg")
    assert r.exit_code == 0, r.output
    figs = root / "s" / "figures"
    names = ("steps_per_episode", "distance_error", "trajectory_last_episode", "state_values",
             "trajectory_greedy_policy")
    for name in names:
        assert (figs / f"{name}.svg").stat().st_size > 1000, name
    values = (figs / "state_values.svg").read_text()
    assert all(f"level {z}" in values for z in (1, 2, 3)) and "⊙ Up, ⊗ Down" in values
    trajectory = (figs / "trajectory_greedy_policy.svg").read_text()
    assert "height above the floor (m)" in trajectory and "in 3-D (8 steps, shortest 8)" in trajectory
    r = cli("plot", "s")  # png too
    assert r.exit_code == 0 and (figs / "state_values.png").read_bytes()[:4] == b"\x89PNG"


def test_the_distance_error_of_a_3d_move_is_its_distance_in_3d():
    from uavq_cli.analysis.plots import _move_error

    t, err = _move_error(np.array([[0, 0, 0, 1000], [100, 0, 0, 1500]], dtype=float), (0.0, 0.0, 1.5))
    assert err.tolist() == [0.5, 0.0] and t.tolist() == [0.0, 0.1]


def test_show_q_one_level_at_a_time(root, cli):
    make_session(root, **_room())
    train_here(root, "s", episodes=3)
    pol = cli("show-q", "s", "--format", "policy", "--level", "2")
    assert pol.exit_code == 0 and "level 2" in pol.output and "level 1" not in pol.output
    rows = cli("show-q", "s", "--format", "csv", "--level", "3").stdout.splitlines()[1:]
    assert len(rows) == 16 and all(r.split(",")[2] == "3" for r in rows)
    q = json.loads(cli("show-q", "s", "--json", "--level", "1").stdout)["q"]
    assert len(q) == 16 and all(k.endswith(",1") for k in q)
    assert_one_line_error(cli("show-q", "s", "--level", "4"), code=2, contains="levels 1 to 3")
    make_session(root, name="flat")
    assert_one_line_error(cli("show-q", "flat", "--level", "1"), code=2, contains="room with levels")


@pytest.mark.parametrize("grid", [Grid(5, 5, (1, 1), (5, 5), frozenset({(3, 3), (2, 4)})),
                                  Grid(4, 4, (1, 1, 1), (4, 4, 3), frozenset({(2, 2, 1), (3, 3, 2)}), 3)])
def test_the_bitwise_greedy_check_agrees_with_the_general_one_and_with_qlearning(grid, monkeypatch):
    from uavq_cli.analysis import optimality
    from uavq_cli.analysis import reproduce as rp

    nxt, dist, src = rp._tables(grid)
    start = rp._flat(grid, grid.start)
    d0 = int(dist[start])
    rng = np.random.default_rng(7)
    q = rng.integers(-2, 1, size=(400, grid.n_cells, grid.n_actions)).astype(np.float64)  # many ties
    for i in range(0, 400, 4):  # and some optimal tables: +1 on every action that gets closer
        q[i] = np.where(dist[nxt] == dist[:, None] - 1, 1.0, -1.0)
    fast = rp._greedy_optimal(q, start, d0, nxt, dist, src)
    monkeypatch.setattr(optimality, "_greedy_optimal_bits", lambda *a: None)
    general = rp._greedy_optimal(q, start, d0, nxt, dist, src)
    assert fast.tolist() == general.tolist() and fast.any() and not fast.all()
    d = grid.distances_to_goal()
    assert fast.tolist() == [greedy_is_optimal(t.reshape(*grid.shape, grid.n_actions), grid, d) for t in q]


def test_a_3d_warm_start_copies_the_values_and_the_model(root, cli):
    make_session(root, name="simroom", planning={"mode": "sweep", "steps": 0}, **_room())
    train_here(root, "simroom", episodes=3)
    r = cli("init", "lab", "--grid", "4x4x3", "--start", "1,1,1", "--goal", "4,4,3", "--planning", "sweep",
            "--planning-steps", "0", "--from-session", "simroom")
    assert r.exit_code == 0, r.output
    model = json.loads((root / "lab" / "warm-model.json").read_text())["transitions"]
    assert model and all(len(t) == 9 for t in model)
    src, lab = load(root, "simroom"), load(root, "lab")
    assert np.array_equal(src.q, lab.q) and lab.q.shape == (4, 4, 3, 6)
    assert len(lab.model) == len(model)
    train_here(root, "lab", episodes=1)
    assert cli("check", "lab").exit_code == 0
    assert_one_line_error(cli("init", "flat", "--from-session", "simroom"), code=2, contains="grid 4x4x3 there")


# -- drawn in an 80-column terminal --------------------------------------------------------------------

def _on_80_columns(root, *args) -> list[str]:
    from test_render import ANSI, run_on_pty

    code, raw = run_on_pty(root, *args, columns=80)
    assert code == 0, raw[-2000:]
    return ANSI.sub("", raw).replace("\r", "").splitlines()


def test_show_q_of_a_room_with_levels_fits_80_columns_uncut(root):
    make_session(root, **_room())
    lines = _on_80_columns(root, "show-q", "s")
    rows = [ln for ln in lines if ln.startswith("│")]
    assert len(rows) == 4 * 4 * 3 - 1 and all(ln.count("│") == 9 for ln in rows)
    assert not any("…" in ln for ln in lines), "\n".join(lines[:8])  # every value whole, e.g. not -0.7…
    assert max(len(ln) for ln in lines) <= 80


def test_levels_that_do_not_fit_side_by_side_are_stacked_in_rows(root):
    make_session(root, grid={"width": 6, "height": 4, "levels": 4, "start": [1, 1, 1], "goal": [6, 4, 4], "ceiling_m": 5.0})
    lines = _on_80_columns(root, "show-q", "s", "--format", "policy")
    assert not any("…" in ln for ln in lines) and max(len(ln) for ln in lines) <= 80
    headings = [ln for ln in lines if "level 1" in ln or "level 3" in ln]
    assert len(headings) == 2  # two rows of levels: 1 and 2 above, 3 and 4 below
    numbers = [ln.split() for ln in lines if ln.split()[:2] == ["1", "2"]]  # the column numbers over each level
    assert numbers == [[str(x) for x in range(1, 7)] * 2] * 2  # every column of every level
    assert sum(ln.count("G") for ln in lines) == 1  # the goal, 6,4,4, is drawn


def test_levels_side_by_side_when_piped_and_stacked_in_a_narrow_console():
    from rich.console import Console

    from uavq_cli.cli.render import grid_levels_view

    grid = Grid(6, 4, (1, 1, 1), (6, 4, 4), frozenset(), 4)

    def draw(width):
        con = Console(width=width, record=True, color_system=None, file=open("/dev/null", "w"))
        con.print(grid_levels_view(grid))
        return con.export_text().splitlines()

    wide = draw(200)
    assert sum("level 1" in ln and "level 4" in ln for ln in wide) == 1  # one row of four
    for width, per_row in ((80, 2), (60, 2), (40, 1)):
        drawn = draw(width)
        assert max(len(ln.rstrip()) for ln in drawn) <= width
        assert sum(ln.count("level ") for ln in drawn if "level 1" in ln) == per_row


def test_show_q_of_one_level_is_headed_for_that_level(root, cli):
    make_session(root, **_room())
    out = cli("show-q", "s", "--format", "policy", "--level", "2").output
    assert "level by level" not in out and "level 2 of 3" in out
    assert "level by level" in cli("show-q", "s", "--format", "policy").output

# -- levels as distinct as cells -----------------------------------------------------------------------

def test_the_default_room_with_levels_keeps_its_levels_a_cell_size_apart(cli):
    r = cli("init", "r", "--grid", "4x4x3")
    assert r.exit_code == 0, r.output
    assert "1, 2, 3 m" in r.output           # 1 m apart, as the cells are; d = 0.3 m is below half of it
    g = build_config({"grid": {"levels": 3, "start": [1, 1, 1], "goal": [5, 5, 3]}}).grid
    assert (g.level_spacing_m, g.cell_size_m, g.ceiling_m) == (1.0, 1.0, 3.5)


@pytest.mark.parametrize("spacing", ["0.5", "0.6"])
def test_a_level_spacing_at_which_neighbouring_arrival_spheres_overlap_is_refused_but_old_sessions_still_train(
        cli, root, monkeypatch, spacing):
    r = cli("init", "x", "--grid", "3x3x2", "--level-spacing", spacing)
    line = assert_one_line_error(r, code=2, contains="--level-spacing")
    assert not (root / "x").exists()
    assert "below half the level spacing" in line and "above 0.6 m" in line
    # a session an older uavq made with its default 0.5 m: it still loads, trains and takes uavq set
    with monkeypatch.context() as m:
        m.setattr(SessionConfig, "check_levels_distinct", lambda self: None, raising=False)
        make_session(root, "old", grid={"levels": 2, "start": [1, 1, 1], "goal": [3, 3, 2], "width": 3, "height": 3,
                                        "level_spacing_m": 0.5, "ceiling_m": 3.0})
    assert cli("train-episode", "old", "-n", "1", "--quiet").exit_code == 0
    assert cli("set", "old", "--fence-margin", "0.4").exit_code == 0
    assert cli("check", "old").exit_code == 0


@pytest.mark.parametrize("room", ["2d", "3d"])
def test_check_names_the_first_q_value_a_sealed_snapshot_gets_wrong(root, cli, room):
    """A snapshot whose Q-table file and seals are consistent but whose values the journal does not give:
    `check` names the first differing entry, in a room with levels too (before issue 21 it printed
    `error: too many values to unpack (expected 3)` there)."""
    import io

    import numpy as np

    from uavq_cli.session import state_digest
    from uavq_cli.storage import sha256_hex

    make_session(root, **(_room() if room == "3d" else {}))
    train_here(root, "s", episodes=2)
    st = json.loads((root / "s" / "state.json").read_text())
    path = root / "s" / st["q_file"]
    q = np.load(path)
    q.flat[q.size - 1] += 1.0  # the last entry: the goal's last action, which nothing else writes
    buf = io.BytesIO()
    np.save(buf, q)
    path.write_bytes(buf.getvalue())
    st["q_sha256"] = sha256_hex(buf.getvalue())
    st["state_sha256"] = state_digest(st)
    (root / "s" / "state.json").write_text(json.dumps(st))
    r = cli("check", "s")
    last = ",".join(str(n) for n in q.shape[:-1])
    assert r.exit_code != 0 and f"the Q-table (first at Q({last}, action {q.shape[-1] - 1}))" in r.stdout, r.stdout
    assert "Traceback" not in r.stdout + (r.stderr or "")
