"""A team on the autopilots' own firmware (issue 31): two ArduCopter SITL vehicles learn one 3x3 room to a proved
policy, side by side, in one world.

Vehicle 1 is the session's shared ArduCopter (tests/sitl.py), standing over its origin; vehicle 2 is booted for
the test as its own instance (``-I``) with ``--home`` 2 m east of where vehicle 1 stands (read on vehicle 1's
own link), so it really stands on its start cell, 3,1, in the same world: the distances between them are
physical. Each vehicle's room frame is anchored where it stands. A second link to each autopilot streams its own
GLOBAL_POSITION_INT during the whole run, and the test asserts the two never came closer than K·cell − 2d.

Then, on the same two boots (a boot of two instances is most of the test's cost), a second session over the
cells where they landed, ``--on-vehicle-loss continue``: vehicle 2's SITL process is SIGKILLed mid-move, as
its own link sees it (tests/sitl.py KillMidMove: frozen with SIGSTOP where it was seen between two cells,
read to its last word, and killed only if that word is still mid-move), and vehicle 1 must finish its
episode around vehicle 2's cells and land, with nothing committed lost (mavsim kills on the vehicle's own
clock: tests/test_team_mavlink.py).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import time

import pytest

from conftest import journal_records, subprocess_env, uavq_argv
from sitl import SPEEDUP, KillMidMove, WorldPositions, closest_approach_m, companion_priority, home_offset
from test_sitl import assert_landed_and_disarmed, autopilots, uavq  # noqa: F401 (a fixture)

pytestmark = [pytest.mark.sitl, pytest.mark.xdist_group("sitl-ardupilot"),
              pytest.mark.leaves_room]  # vehicle 1 ends at cell 3,3 of its 3x3 room: last on the shared vehicle

CELL_M, RADIUS_M, SEPARATION = 1.0, 0.3, 1


def preflight(root, ap, name):
    """A one-vehicle session's ``preflight --wait`` on ``ap``: until its EKF has a position (so its
    GLOBAL_POSITION_INT is its place in the world); a fresh ArduCopter also opens the test's link, SERIAL1,
    only once its main link is connected."""
    r = uavq(root, "init", name, "--backend", "mavlink", "--connect", ap.url)
    assert r.returncode == 0, r.stderr
    r = uavq(root, "preflight", name, "--wait", "150")
    assert r.returncode == 0, (r.stdout, r.stderr)


def test_two_arducopters_learn_a_room_to_a_proved_policy_never_come_close_and_lose_nothing_to_a_kill(root, autopilots):
    v1 = autopilots("ardupilot")
    preflight(root, v1, "v1")
    lat, lon = world_fix(v1)
    v2 = autopilots("ardupilot", home=home_offset(lat, lon, 584.0, 0.0, 2.0 * CELL_M))  # cell 3,1: 2 m east
    assert v2.instance != v1.instance
    preflight(root, v2, "v2")

    r = uavq(root, "init", "t", "--grid", "3x3", "--vehicles", "2", "--start", "1,1", "--start", "3,1",
             "--planning", "rmax", "--epsilon", "0", "--move", "trajectory", "--backend", "mavlink",
             "--connect", v1.url, "--connect", v2.url)
    assert r.returncode == 0, r.stderr

    with WorldPositions(v1, (lat, lon)) as w1, WorldPositions(v2, (lat, lon)) as w2:
        r = uavq(root, "train-episode", "t", "--until-converged", "--quiet", timeout=240)
    assert r.returncode == 0, r.stderr
    assert "proved optimal" in r.stdout, r.stdout
    assert uavq(root, "check", "t").returncode == 0

    status = json.loads(uavq(root, "status", "t", "--json").stdout)
    assert status["proof"]["proved"]
    recs = journal_records(root, "t")
    assert {x["vehicle"] for x in recs if x.get("t") == "step"} == {1, 2}  # both learned the one table

    # both watched all along, both flew (samples from before the takeoff to after the landing)
    assert len(w1.samples) > 100 and len(w2.samples) > 100, (len(w1.samples), len(w2.samples))
    # one world: standing on their start cells before the take-off, 2 m apart, as the homes put them
    (_, n1, e1, _, _), (_, n2, e2, _, _) = w1.samples[0], w2.samples[0]
    assert abs(n2 - n1) < 0.3 and abs(e2 - e1 - 2.0 * CELL_M) < 0.3, (w1.samples[0], w2.samples[0])
    closest, pairs = closest_approach_m(w1, w2, SPEEDUP["ardupilot"])
    assert pairs > 200
    assert closest >= SEPARATION * CELL_M - 2 * RADIUS_M, closest
    print(f"closest approach {closest:.2f} m over {pairs} pairs of samples")
    for ap in (v1, v2):
        assert_landed_and_disarmed(ap)

    # the same two boots, a second session over the cells where they landed: vehicle 2 killed mid-move
    cells = [tuple(v["cell"]) for v in status["vehicles"]]
    assert cells == held_cells(recs, [(1, 1), (3, 1)])
    kill_one_mid_move(root, (v1, v2), (lat, lon), cells)


class Watched:
    """A copy of a :class:`WorldPositions`' samples."""

    def __init__(self, w):
        self.samples, self.boot_s = list(w.samples), list(w.boot_s)


def held_cells(recs: list[dict], starts: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """Each vehicle's cell after a team journal's committed moves (steps and flights back) from ``starts``."""
    cells = {1: starts[0], 2: starts[1]}
    for x in recs:
        if x.get("t") in ("step", "return"):
            cells[x["vehicle"]] = tuple(x["s2"])
    return [cells[1], cells[2]]


class MidMove:
    """Whether vehicle 2, on a GLOBAL_POSITION_INT sample (KillMidMove), is certainly flying a move of the kill's
    session: at its flight altitude, at least 0.3 m/s along a row or a column, out of the arrival radius d of the
    cell it left and more than d + MARGIN_M short of the cell it is bound for (so uavq, whose own latest position
    is at most a sample ahead of this one, cannot have judged it arrived: arrival is inside d). Not a move into
    the goal or vehicle 1's start (a lost vehicle's cells stay reserved: vehicle 1 could not finish), and only
    while vehicle 1 has not finished an episode (it must have one to finish). Its answer: ``(from, to,
    journal lines committed so far)``, the lines read while vehicle 2 stands frozen."""

    MARGIN_M, MIN_SPEED_MPS, MIN_ALT_M = 0.1, 0.3, 0.5

    def __init__(self):
        self.session = None  # (journal path, anchor N/E of vehicle 2, its cell there, goal, vehicle 1's start)

    def __call__(self, msg, north_m: float, east_m: float):
        if self.session is None or msg.relative_alt < self.MIN_ALT_M * 1000:
            return None
        path, (n0, e0), (x0, y0), goal, start1 = self.session
        gx, gy = x0 + (east_m - e0) / CELL_M, y0 + (north_m - n0) / CELL_M  # grid x east, y north (heading 90)
        ve, vn = msg.vy / 100.0, msg.vx / 100.0
        if math.hypot(ve, vn) < self.MIN_SPEED_MPS:
            return None
        along_x = abs(ve) >= abs(vn)
        u, w, du = (gx, gy, ve) if along_x else (gy, gx, vn)
        if abs(w - round(w)) > 0.25:
            return None
        frm = math.floor(u) if du > 0 else math.ceil(u)
        to = frm + (1 if du > 0 else -1)
        if abs(u - frm) * CELL_M < RADIUS_M or abs(to - u) * CELL_M < RADIUS_M + self.MARGIN_M:
            return None
        s, s2 = ((frm, round(w)), (to, round(w))) if along_x else ((round(w), frm), (round(w), to))
        if not all(1 <= c <= 3 for c in (*s, *s2)) or {s, s2} & {goal, start1}:
            return None
        data = path.read_bytes()
        lines = data[:data.rfind(b"\n") + 1].decode().splitlines()  # whole lines: the others are being written
        if any(x.get("t") == "step" and x["vehicle"] == 1 and x["done"]
               for x in (json.loads(ln.split(" ", 1)[1]) for ln in lines)):
            return None
        return s, s2, lines


def kill_one_mid_move(root, aps, origin: tuple[float, float], cells: list[tuple[int, int]]) -> None:
    """A second session over the cells the two stand on, ``--on-vehicle-loss continue``; vehicle 2's SITL
    SIGKILLed mid-move (:class:`MidMove`); then vehicle 1 must finish its episode around vehicle 2's cells and
    land, and nothing committed may be lost."""
    v1, v2 = aps
    corners = [(1, 3), (3, 3), (1, 1), (3, 1)]
    goal = max(corners, key=lambda c: min(abs(c[0] - x) + abs(c[1] - y) for x, y in cells))
    r = uavq(root, "init", "k", "--grid", "3x3", "--vehicles", "2", "--start", f"{cells[0][0]},{cells[0][1]}",
             "--start", f"{cells[1][0]},{cells[1][1]}", "--goal", f"{goal[0]},{goal[1]}", "--planning", "rmax",
             "--epsilon", "0", "--move", "trajectory", "--backend", "mavlink", "--connect", v1.url,
             "--connect", v2.url)
    assert r.returncode == 0, r.stderr
    mid_move = MidMove()
    with WorldPositions(v1, origin) as w1, KillMidMove(v2, origin, mid_move) as w2:
        deadline = time.monotonic() + 30.0
        while not (w1.samples and w2.samples):
            assert time.monotonic() < deadline, "no GLOBAL_POSITION_INT from both vehicles on their test links in 30 s"
            time.sleep(0.01)
        anchor2 = w2.samples[-1][1:3]  # where it stands, on the ground: where uavq anchors its room frame
        mid_move.session = (root / "k" / "journal.jsonl", anchor2, cells[1], goal, cells[0])
        w2.arm()
        t0 = time.monotonic()
        p = subprocess.Popen(uavq_argv("train-episode", "k", "--episodes", "20", "--on-vehicle-loss", "continue"),
                             env=subprocess_env(root), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             preexec_fn=companion_priority)
        try:
            out, err = p.communicate(timeout=180)
        finally:
            if p.poll() is None:
                p.kill()
    print(f"$ uavq train-episode k --episodes 20 --on-vehicle-loss continue -> exit {p.returncode} after "
          f"{time.monotonic() - t0:.1f} s\n{out}{err}", flush=True)
    print(f"freezes of vehicle 2: {[(round(s[1], 2), round(s[2], 2), v and v[:2]) for s, v in w2.attempts]}")
    assert w2.error is None, f"the test's watch of vehicle 2 failed: {w2.error!r}"
    assert w2.killed.is_set(), f"vehicle 2 was never frozen mid-move ({len(w2.attempts)} freezes): {w2.attempts}"
    s, s2, before = w2.verdict
    assert not v2.running

    # uavq: the documented exit and one line naming vehicle 2 lost, its link, and where to put it back
    assert p.returncode == 1, (out, err)
    errors = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in err, err
    assert "vehicle 2 was lost: link lost" in errors[0], errors[0]
    assert "the others flew on and landed (--on-vehicle-loss continue)" in errors[0], errors[0]
    assert f"put vehicle 2 back on cell {s[0]},{s[1]}" in errors[0], errors[0]

    recs = journal_records(root, "k")
    # nothing committed before the kill was lost: the journal then, read with vehicle 2 frozen, begins the journal now
    lines = (root / "k" / "journal.jsonl").read_text().splitlines()
    assert lines[:len(before)] == before
    lost = [x for x in recs if x.get("t") == "lost"]
    assert [(x["vehicle"], x["reason"], x["safe"], tuple(x["s"]), tuple(x["s2"])) for x in lost] == [
        (2, "link_lost", False, s, s2)], (lost, (s, s2))  # the move it was killed in, as its own link saw it
    # that move is not committed: vehicle 2 holds the cell it left, and nothing of it comes after
    v2_moves = [x for x in recs if x.get("t") in ("step", "return") and x["vehicle"] == 2]
    assert all(recs.index(x) < recs.index(lost[0]) for x in v2_moves)
    assert (tuple(v2_moves[-1]["s2"]) if v2_moves else cells[1]) == s
    # vehicle 1 flew on to the end of its episode, then back to its start, never into vehicle 2's cells
    after = recs[recs.index(lost[0]):]
    v1_steps = [x for x in after if x.get("t") == "step" and x["vehicle"] == 1]
    assert v1_steps and v1_steps[-1]["done"], v1_steps[-1:]
    assert held_cells(recs, cells)[0] == cells[0]
    assert not {tuple(x["s2"]) for x in after if x.get("vehicle") == 1 and "s2" in x} & {s, s2}
    # ... nor did its autopilot take it there: its own positions after the kill, against vehicle 2's cells
    reserved = [(anchor2[0] + (c[1] - cells[1][1]) * CELL_M, anchor2[1] + (c[0] - cells[1][0]) * CELL_M) for c in (s, s2)]
    flown1 = [x for x in w1.samples if x[0] > w2.kill_wall]
    assert flown1, "no position of vehicle 1 after the kill"
    inside = [x for x in flown1 for n, e in reserved if abs(x[1] - n) < CELL_M / 2 and abs(x[2] - e) < CELL_M / 2]
    assert not inside, inside[:3]
    dead = w2.kill_sample
    nearest = min(math.hypot(x[1] - dead[1], x[2] - dead[2]) for x in flown1)
    assert nearest >= SEPARATION * CELL_M - 2 * RADIUS_M, nearest
    before_kill = Watched(w1), Watched(w2)
    before_kill[0].samples = [x for x in w1.samples if x[0] <= w2.kill_wall]
    closest, pairs = closest_approach_m(*before_kill, SPEEDUP["ardupilot"])
    assert closest >= SEPARATION * CELL_M - 2 * RADIUS_M, closest
    print(f"vehicle 2 killed mid-move {s[0]},{s[1]} -> {s2[0]},{s2[1]} at N {dead[1] - anchor2[0]:+.2f} "
          f"E {dead[2] - anchor2[1]:+.2f} m from its anchor, after {len(w2.attempts)} freeze(s); vehicle 1 then "
          f"flew {len(v1_steps)} steps, never closer than {nearest:.2f} m to where vehicle 2 died; closest before "
          f"the kill {closest:.2f} m over {pairs} pairs")
    # ... and landed: its own autopilot says disarmed, on the ground
    link = v1.aux()
    try:
        assert link.wait_disarmed(30.0), "vehicle 1's autopilot still reports ARMED"
        assert link.request("EXTENDED_SYS_STATE").landed_state == link.mav.MAV_LANDED_STATE_ON_GROUND
    finally:
        link.close()

    # what uavq said agrees with the journal: each finished episode's steps, the session's total, its check
    for line in out.splitlines():
        if line.startswith("vehicle ") and " episode " in line:
            v, e, n = int(line.split()[1]), int(line.split()[3].rstrip(":")), int(line.split()[4])
            assert n == sum(1 for x in recs if x.get("t") == "step" and x["vehicle"] == v and x["episode"] == e), line
    status = json.loads(uavq(root, "status", "k", "--json").stdout)
    assert status["total_steps"] == sum(1 for x in recs if x.get("t") == "step")
    assert status["vehicles"][1]["lost"]["reason"] == "link_lost" and "lost" not in status["vehicles"][0]
    assert uavq(root, "check", "k").returncode == 0


def world_fix(ap) -> tuple[float, float]:
    """Where ``ap`` stands in the world (its GLOBAL_POSITION_INT, on the test's link), LAT, LON in degrees."""
    link = ap.aux()
    try:
        here = link.request("GLOBAL_POSITION_INT")
    finally:
        link.close()
    return here.lat / 1e7, here.lon / 1e7


MIXED_SPEEDUP = 4.0  # PX4 SIH's (tests/sitl.py): both clocks at one rate, so the two fly one world's time


@pytest.mark.own_vehicle
@pytest.mark.skipif(not os.environ.get("UAVQ_SITL_TEAM"),
                    reason="a mixed ArduCopter + PX4 team is too long for the suite's PX4 lane: make sitl-team "
                           "runs it (UAVQ_SITL_TEAM=1, with UAVQ_ARDUCOPTER_SITL and UAVQ_PX4_SITL set)")
def test_a_mixed_arducopter_and_px4_team_learns_a_room_to_a_proved_policy(root, autopilots):
    """PX4 SIH boots where its SIH puts it; ArduCopter is booted 2 m east of where PX4 stands, at PX4's
    clock rate. The same room, the same checks as the two ArduCopters'."""
    px4 = autopilots("px4", fresh=True)
    preflight(root, px4, "v1")
    lat, lon = world_fix(px4)
    copter = autopilots("ardupilot", speedup=MIXED_SPEEDUP, home=home_offset(lat, lon, 489.4, 0.0, 2.0 * CELL_M))
    preflight(root, copter, "v2")

    r = uavq(root, "init", "t", "--grid", "3x3", "--vehicles", "2", "--start", "1,1", "--start", "3,1",
             "--planning", "rmax", "--epsilon", "0", "--move", "trajectory", "--backend", "mavlink",
             "--connect", px4.url, "--connect", copter.url)
    assert r.returncode == 0, r.stderr
    r = uavq(root, "set", "t", "--fence-margin", "1.0")  # PX4 SITL's take-off wanders (tests/test_sitl.py)
    assert r.returncode == 0, r.stderr

    with WorldPositions(px4, (lat, lon)) as w1, WorldPositions(copter, (lat, lon)) as w2:
        r = uavq(root, "train-episode", "t", "--until-converged", timeout=600)
    assert r.returncode == 0, r.stderr
    assert "proved optimal" in r.stdout, r.stdout
    assert uavq(root, "check", "t").returncode == 0
    recs = journal_records(root, "t")
    assert {x["vehicle"] for x in recs if x.get("t") == "step"} == {1, 2}
    (_, n1, e1, _, _), (_, n2, e2, _, _) = w1.samples[0], w2.samples[0]
    print(f"on the ground: PX4 at N {n1:.2f} E {e1:.2f} m, ArduCopter at N {n2:.2f} E {e2:.2f} m")
    closest, pairs = closest_approach_m(w1, w2, MIXED_SPEEDUP)
    print(f"closest approach {closest:.2f} m over {pairs} pairs of samples")
    assert pairs > 200 and closest >= SEPARATION * CELL_M - 2 * RADIUS_M, closest
    for ap in (px4, copter):
        assert_landed_and_disarmed(ap)
