"""The paper's room on one battery, on the autopilots' own firmware (issue 30's "in CI" point).

The paper's room as ``uavq init`` makes it by default (5x5 cells of 1 m, start 1,1, goal 5,5), learned
with ``--planning rmax --epsilon 0`` and flown ``--move trajectory``: ``train-episode --until-converged``
proves the greedy policy optimal, and ``fly-policy`` right after flies the 8 optimal steps, all on one
boot of the vehicle and its battery. The battery is the vehicle's own word (SYS_STATUS on the test's own
link), read before and after; the boot is the vehicle's own clock (SYSTEM_TIME.time_boot_ms only grows
within one boot) and the process the test holds. uavq must never have reported a low battery: both
commands exit 0 and neither says a word of the battery. PX4 SIH's battery is a linear drain with armed time
that refills when the vehicle disarms: the test gives it a stated pack (SIM_BAT_DRAIN, PX4_DRAIN_S) and sums
what the two commands drew.

By hand (docs/moves.md) ArduCopter 4.7 flew the training in 155 s of vehicle time and landed at 57 %;
PX4 1.16 SIH in 187 s. Each runs on its firmware's shared vehicle (tests/sitl.py), booted afresh when its
battery is not full, at the suite's speed-up.
"""

from __future__ import annotations

import re

import pytest

from processes import Background
from sitl import ALTITUDE_M
from test_sitl import FIRMWARES, assert_landed_and_disarmed, autopilots, set_fence, uavq  # noqa: F401 (a fixture)
from uavq_cli.session import open_session

pytestmark = [pytest.mark.sitl, pytest.mark.leaves_room]  # the paper's room ends at 5,5: last on the shared vehicle

FULL_PCT = 95        # a battery this full or fuller counts as a fresh one (a shared vehicle that flew a move or two)
# PX4 SIH's SIM_BAT_DRAIN for this test: full to empty after 10 minutes armed (vehicle time), a 1.5 kg frame's
# pack. (ArduCopter's simulated 3300 mAh pack empties after about 340 s of this flight: 51 % for 173 s, measured;
# PX4 is armed about 300 s for the same room, 87 % of such a pack, over the 75 % above the minimum, measured.)
PX4_DRAIN_S = 600
MIN_LEFT_PCT = 25.0  # the session's battery minimum (uavq's default --battery-min): the whole run stays above it


def battery_and_clock(ap) -> tuple[int, int]:
    """(battery %, the vehicle's time since boot in ms), on the test's own link."""
    link = ap.aux()
    try:
        return link.request("SYS_STATUS").battery_remaining, link.request("SYSTEM_TIME").time_boot_ms
    finally:
        link.close()


class BatteryWatch(Background):
    """While uavq flies: the vehicle's own battery (SYS_STATUS) and clock (SYSTEM_TIME), asked on the test's
    link about twice a second of wall time. Keeps the lowest charge seen and whether the clock ever went
    back (a reboot). A context manager: the link is closed when the command is done."""

    def __init__(self, ap):
        super().__init__()
        self.link = ap.aux()
        self.first_pct, self.lowest_pct, self.samples, self.clock_went_back = None, 101, 0, False
        self._last_ms = -1

    def _run(self) -> None:
        while not self._stop.wait(0.5):
            try:
                pct = self.link.request("SYS_STATUS", timeout_s=2.0).battery_remaining
                ms = self.link.request("SYSTEM_TIME", timeout_s=2.0).time_boot_ms
            except TimeoutError:
                continue
            self.first_pct = pct if self.first_pct is None else self.first_pct
            self.lowest_pct, self.samples = min(self.lowest_pct, pct), self.samples + 1
            self.clock_went_back |= ms < self._last_ms
            self._last_ms = ms

    def _close(self) -> None:
        self.link.close()


@pytest.mark.parametrize("firmware", FIRMWARES)
def test_the_paper_s_room_is_proved_optimal_and_flown_on_one_battery(root, autopilots, firmware):
    ap = autopilots(firmware)
    r = uavq(root, "init", "p", "--planning", "rmax", "--epsilon", "0", "--move", "trajectory",
             "--altitude", f"{ALTITUDE_M[firmware]:g}", "--backend", "mavlink", "--connect", ap.url)
    assert r.returncode == 0, r.stderr
    set_fence(root, firmware, "p")
    with open_session(root, "p") as s:  # the paper's room: uavq's defaults
        g = s.config.grid
        assert (g.width, g.height, tuple(g.start), tuple(g.goal), g.cell_size_m) == (5, 5, (1, 1), (5, 5), 1.0), g

    # (preflight first: a fresh ArduCopter opens the test's link, SERIAL1, once its main link is connected)
    r = uavq(root, "preflight", "p", "--wait", "150")
    assert r.returncode == 0, (r.stdout, r.stderr)
    # (preflight --wait's verdict on the real firmware: PX4's only here, ArduCopter's in test_sitl.py's battery swap)
    assert "ready to fly" in r.stdout and f"waiting for a heartbeat on {ap.url}" in r.stderr, r.stderr
    assert ("ArduPilot 4.7" if firmware == "ardupilot" else "PX4 1.16") in r.stdout, r.stdout
    pct0, boot_ms0 = battery_and_clock(ap)
    if pct0 < FULL_PCT:  # the vehicle a test before flew: a fresh battery, as a lab starts its day
        ap.stop()
        ap.start()
        r = uavq(root, "preflight", "p", "--wait", "150")
        assert r.returncode == 0, (r.stdout, r.stderr)
        pct0, boot_ms0 = battery_and_clock(ap)
    assert pct0 >= FULL_PCT, pct0
    starts, proc = ap.starts, ap.proc
    if firmware == "px4":
        # PX4's battery simulator drains linearly with armed time to SIM_BAT_MIN_PCT (50 %) in a minute and stops
        # there (51 % read in flight, measured): a stated pack instead, empty after PX4_DRAIN_S armed
        link = ap.aux()
        try:
            link.set_param("SIM_BAT_MIN_PCT", 0)
            link.set_param("SIM_BAT_DRAIN", PX4_DRAIN_S)
        finally:
            link.close()

    with BatteryWatch(ap) as trained:
        r = uavq(root, "train-episode", "p", "--until-converged", "--quiet")
    assert r.returncode == 0, (r.stdout, r.stderr)
    said = r.stdout + r.stderr
    assert re.search(r"proved optimal after \d+ moves", said), said
    assert_landed_and_disarmed(ap)
    pct_trained, _ = battery_and_clock(ap)

    with BatteryWatch(ap) as flown:
        r = uavq(root, "fly-policy", "p")
    assert r.returncode == 0, (r.stdout, r.stderr)
    assert "8 steps (shortest 8) — optimal" in r.stdout, r.stdout
    said += r.stdout + r.stderr
    assert_landed_and_disarmed(ap)

    pct1, boot_ms1 = battery_and_clock(ap)
    with open_session(root, "p") as s:
        flight_s = s.total_flight_s
        moves = s.total_steps
    assert_every_committed_move_arrived_in(root, "p")
    print(f"{firmware}: proved after {moves} moves, {flight_s:.1f} s of training flight; battery {pct0} % -> "
          f"{pct_trained} % after training -> {pct1} % after fly-policy; lowest in flight {trained.lowest_pct} % "
          f"({trained.samples} readings) while training, {flown.lowest_pct} % ({flown.samples}) flying the policy",
          flush=True)
    # one boot: the same process, no start since, and the vehicle's own clock ran on through both commands
    assert ap.starts == starts and ap.proc is proc and ap.running
    assert boot_ms1 - boot_ms0 >= 1000.0 * flight_s, (boot_ms0, boot_ms1, flight_s)
    assert not trained.clock_went_back and not flown.clock_went_back
    # the vehicle's own battery never reached the minimum: after, and at every reading in flight
    assert trained.samples >= 10 and flown.samples >= 2, (trained.samples, flown.samples)
    assert min(pct1, trained.lowest_pct, flown.lowest_pct) > MIN_LEFT_PCT, (pct0, trained.lowest_pct, pct_trained,
                                                                             flown.lowest_pct, pct1)
    # and what both flights drew, together, from the one battery: PX4's simulator refills its battery when the
    # vehicle disarms (100 % read after each landing, measured), so each command's draw is counted from its own
    # first reading and the two are summed; ArduCopter's pack simply carries its charge over
    used_pct = (pct0 - trained.lowest_pct) + (flown.first_pct - flown.lowest_pct)
    print(f"{firmware}: {used_pct} % of one battery used by training and fly-policy together", flush=True)
    assert used_pct > 0 and pct0 - used_pct > MIN_LEFT_PCT, (pct0, used_pct)
    # uavq never stopped for the battery: both commands ended 0 (a low battery lands, pauses and exits 1) and
    # neither said a word of it
    assert "battery" not in said.lower(), said


def assert_every_committed_move_arrived_in(root, name: str) -> None:
    import math

    with open_session(root, name) as s:
        steps = list(s.read_steps())
    assert steps
    for st in steps:
        target = (st.s2[0] - 1.0, st.s2[1] - 1.0)  # 1 m cells, cell 1,1 at the origin
        assert math.dist(st.vehicle.pos_m[:2], target) <= 0.3 + 1e-9, (st, target)
