"""Real autopilots for the tests: ArduPilot Copter SITL and PX4 SITL (SIH), started and always stopped.

Where the firmware comes from (CI sets these from ``../shared/sitl`` in ``.ci/run``):

- ``UAVQ_ARDUCOPTER_SITL``: the ``arducopter`` SITL binary (ArduPilot: ``./waf configure --board sitl &&
  ./waf copter`` builds ``build/sitl/bin/arducopter``); its defaults file is ``UAVQ_ARDUCOPTER_PARM``, or
  ``copter.parm`` beside the binary, or ArduPilot's ``Tools/autotest/default_params/copter.parm``.
- ``UAVQ_PX4_SITL``: a PX4 SITL build directory holding ``bin/px4`` and ``etc/`` (PX4: ``make px4_sitl
  sihsim_quadx`` builds ``build/px4_sitl_default``), or a ``.tar.gz`` of one (unpacked once per run).

Without them the SITL tests skip and say how to point uavq at a build. Every instance gets its own
temporary working directory and its own instance number, taken with a lock file in the system's
temporary directory so that test runs side by side never share ports; its ports are checked free too.
Vehicle clocks run ``UAVQ_SITL_SPEEDUP`` times the wall clock (ArduCopter 10, PX4 4 by default).
Each runs at a higher CPU priority (nice ``UAVQ_SITL_NICE``, -10) where the OS allows, as physics would.

Each instance also has a second MAVLink link for the test itself (ArduCopter SERIAL1 on TCP, PX4's
onboard-payload UDP link), so a test can set parameters and read the vehicle's own state while uavq
holds the main link.

A running SITL burns CPU whether it flies or not, and an ArduCopter boot takes 4.6-5.5 s of wall time
before its EKF3 is ready, so :class:`SharedAutopilots` keeps one booted vehicle per firmware for a whole
test session (stopped after the firmware's last test) and hands it to
each test in a known state, checked on the vehicle's own link, not assumed: disarmed and landed, every
parameter a test changed set back (and read back), the boot's flight mode, a battery above half, and
standing in the tests' 3x2 room, or over the origin (cell 1,1) for a test that asks (uavq flies ArduCopter back
there if a test left it elsewhere; PX4 is booted). Whatever
cannot be put back — a test that glitched the EKF says so with :meth:`Autopilot.taint`, a check that
fails, a process that died — costs a fresh boot instead. The suite runs each firmware's tests on one
pytest-xdist worker (the ``xdist_group`` marks), so each session boots each firmware once plus the
boots its tests ask for (battery swaps, kills).

A new SITL test stays cheap (the PX4 lane is the suite's critical path, its tests one after another) when it
takes its firmware's shared vehicle (``autopilots(firmware)``; a fresh boot only when boot parameters are
what it tests), flies the 3x2 room ``--move trajectory`` (``ROOM_3X2``: the next test takes the vehicle where
it lands; ``at_origin=True`` for a smaller room, the ``leaves_room`` mark if it lands outside, ``flies=False``
if it never takes off), keeps its episodes short (a seed whose episode is the shortest path, ``--max-steps``),
waits for events and never for a timeout an event could end (give uavq what its wait is for: mocap poses),
and flies PX4 only for what ArduCopter cannot show (the ArduCopter lane has slack).
"""

from __future__ import annotations

import atexit
import fcntl
import os
import shutil
import signal
import socket
import subprocess
import tarfile
import tempfile
import threading
import time
from pathlib import Path
from typing import Optional

import pytest

from processes import Background

ENV_ARDUCOPTER, ENV_ARDUCOPTER_PARM, ENV_PX4 = "UAVQ_ARDUCOPTER_SITL", "UAVQ_ARDUCOPTER_PARM", "UAVQ_PX4_SITL"
SPEEDUP = {"ardupilot": 10.0, "px4": 4.0}
HOME = "-35.363261,149.165230,584,353"  # ArduPilot's test field (CMAC)
# where each simulator's vehicle boots (ArduPilot: HOME; PX4 SIH: its SIH_LOC_LAT0/LON0/H0 defaults, float32),
# as a session's --gps-origin: the SITL truth mocap source measures its poses from there
GPS_ORIGIN = {"ardupilot": "-35.363261,149.165230,584", "px4": "47.397743225,8.545594215,489.4"}
# every PX4 vehicle's: no flight log (measured: 56 % of a core idle at 4x, 45 % without the log); and a landing
# that ends as soon as the vehicle is down: the descent at MPC_LAND_SPEED all the way (no 0.3 m/s crawl in the
# last metre), the land detector's 1 s trigger cut to 0.3 s and the disarm 0.5 s after it, not 2 s. uavq's
# landing is judged the same (landed, disarmed, on the vehicle's own word); from the LAND command to disarmed
# took 2.6 s of wall time at 4x, 0.9 s with these (measured, one flight each): about 20 PX4 flights in a run
PX4_BOOT_PARAMS = {"SDLOG_MODE": -1, "MPC_LAND_CRWL": 0.7, "LNDMC_TRIG_TIME": 0.3, "COM_DISARM_LAND": 0.5}
# every ArduCopter vehicle's: no dataflash log either (measured at 10x, hovering: 36 % of a core with it, 29 %
# without; 8 MB of log a short flight), which the tests never read
ARDUCOPTER_BOOT_PARAMS = {"LOG_BACKEND_TYPE": 0}
# PX4's onboard-mode streams on its offboard link that uavq does not read: 1,200 of its 1,500 messages a second
# at 4x (measured), each a datagram PX4 sends and uavq receives and parses; a real vehicle at 1x sends a quarter
PX4_UNREAD_STREAMS = ("ATTITUDE", "ATTITUDE_QUATERNION", "GLOBAL_POSITION_INT", "HIGHRES_IMU", "ODOMETRY",
                      "ALTITUDE", "DISTANCE_SENSOR", "ATTITUDE_TARGET", "POSITION_TARGET_LOCAL_NED",
                      "SERVO_OUTPUT_RAW_0", "VFR_HUD")
# PX4's MAVLink links on a test vehicle (px4-rc.mavlink, in place of PX4's own), each its (local port, the port
# it sends to) + the instance number, as PX4 numbers them: uavq's offboard link without the streams above, the
# tests' own link (PX4's onboard-payload link) and SIH's ground truth (HIL_STATE_QUATERNION, for the SITL-truth
# mocap source; not its 200 Hz HIL_ACTUATOR_CONTROLS, which nothing here reads). Not PX4's GCS and gimbal links,
# which no test uses: PX4 streams on every link it starts, listened to or not (measured at 4x: PX4 idle 22 % of a
# core with these three, 26-29 % with its own five)
PX4_PORTS = {"uavq": (14580, 14540), "tests": (14280, 14030), "truth": (19450, 19410)}


def _px4_links() -> str:
    (uavq, uavq_to), (tests, tests_to), (truth, truth_to) = (
        (f"$(({local}+px4_instance))", f"$(({remote}+px4_instance))") for local, remote in PX4_PORTS.values())
    return "".join([f"mavlink start -x -u {uavq} -r 4000000 -f -m onboard -o {uavq_to}\n",
                    *(f"mavlink stream -u {uavq} -s {name} -r 0\n" for name in PX4_UNREAD_STREAMS),
                    f"mavlink start -x -u {tests} -r 4000 -f -m onboard -o {tests_to}\n",
                    f"mavlink start -x -u {truth} -r 400000 -m custom -o {truth_to}\n",
                    f"mavlink stream -r 25 -s HIL_STATE_QUATERNION -u {truth}\n"])


# UAVQ_SITL_LOCK_DIR moves it (tests/test_sitl_skips.py checks that a run without firmware takes no lock there)
LOCK_DIR = Path(os.environ.get("UAVQ_SITL_LOCK_DIR") or Path(tempfile.gettempdir()) / "uavq-sitl-instances")
INSTANCES = {"ardupilot": range(1, 30), "px4": range(1, 10)}  # PX4 shares one port above instance 9
BIND_ATTEMPTS = 5


def speedup(firmware: str) -> float:
    value = os.environ.get("UAVQ_SITL_SPEEDUP")
    return float(value) if value else SPEEDUP[firmware]


def arducopter_paths() -> tuple[Path, Path]:
    """(binary, defaults file), or skip saying how to get them."""
    where = os.environ.get(ENV_ARDUCOPTER)
    if not where:
        pytest.skip(f"ArduCopter SITL tests need {ENV_ARDUCOPTER}=/path/to/arducopter (ArduPilot: ./waf configure "
                    f"--board sitl && ./waf copter builds build/sitl/bin/arducopter; {ENV_ARDUCOPTER_PARM} names "
                    f"its defaults file, Tools/autotest/default_params/copter.parm)")
    binary = Path(where)
    if not (binary.is_file() and os.access(binary, os.X_OK)):
        pytest.fail(f"{ENV_ARDUCOPTER}={where} is not an executable file")
    parm = os.environ.get(ENV_ARDUCOPTER_PARM)
    candidates = [Path(parm)] if parm else [binary.parent / "copter.parm",
                                             binary.parents[3] / "Tools/autotest/default_params/copter.parm"
                                             if len(binary.parents) > 3 else binary.parent / "copter.parm"]
    for c in candidates:
        if c.is_file():
            return binary, c
    pytest.fail(f"no ArduCopter defaults file: set {ENV_ARDUCOPTER_PARM} (tried {', '.join(map(str, candidates))})")


_px4_unpacked: dict[str, Path] = {}


def require_firmware(firmware: str) -> None:
    """Skip at once, saying how to point uavq at a build, when ``firmware``'s SITL is not configured: before
    any lock, slot, directory or process is taken for it (a test that will skip must not queue for a flying
    slot, nor leave a half-made vehicle for the next test to trip over)."""
    env = ENV_ARDUCOPTER if firmware == "ardupilot" else ENV_PX4
    if not os.environ.get(env):
        arducopter_paths() if firmware == "ardupilot" else px4_tree()  # each skips with its own reason


def px4_tree() -> Path:
    """A directory with PX4's ``bin/px4`` and ``etc/``, or skip saying how to get one."""
    where = os.environ.get(ENV_PX4)
    if not where:
        pytest.skip(f"PX4 SITL tests need {ENV_PX4}=/path/to/PX4-Autopilot/build/px4_sitl_default (PX4: make "
                    f"px4_sitl sihsim_quadx), or a .tar.gz of such a directory")
    path = Path(where)
    if path.is_file() and path.name.endswith((".tar.gz", ".tgz")):
        if where not in _px4_unpacked:
            dest = Path(tempfile.mkdtemp(prefix="uavq-px4-"))
            atexit.register(shutil.rmtree, dest, True)
            with tarfile.open(path) as tar:
                try:
                    tar.extractall(dest, filter="tar")  # keeps the px4-* command links
                except TypeError:  # a Python without extraction filters
                    tar.extractall(dest)
            tops = [p for p in dest.iterdir() if (p / "bin" / "px4").exists()]
            if not tops:
                pytest.fail(f"{ENV_PX4}={where}: no */bin/px4 in the archive")
            _px4_unpacked[where] = tops[0]
        path = _px4_unpacked[where]
    if not (path / "bin" / "px4").exists() or not (path / "etc").is_dir():
        pytest.fail(f"{ENV_PX4}={where} holds no bin/px4 and etc/ (a PX4 px4_sitl_default build directory)")
    return path


def _physics_priority() -> None:
    """In the autopilot's child process before it runs: a higher CPU priority (``UAVQ_SITL_NICE``, -10 by
    default) where the OS allows it. A SITL is the vehicle *and* its physics: starved of CPU on a loaded
    machine, PX4 SIH's simulated sensors miss their deadlines ("Preflight Fail: No valid data from Baro 0"),
    its failsafe lands the vehicle mid-flight and a test fails for what no real vehicle would do (seen with
    two busy loops beside a 2-core run). Its threads inherit the priority; without the privilege it stays.
    (Run as root, PX4 gives its own tasks SCHED_FIFO — sih, the estimator and controller work queues — so
    this raises its main thread, a third of a core, and ArduCopter as a whole; two PX4 SIH beside each other
    and a busy loop still starved once: the suite never runs two at once, tests/test_sitl_mocap.py.)"""
    try:
        os.setpriority(os.PRIO_PROCESS, 0, int(os.environ.get("UAVQ_SITL_NICE", "-10")))
    except (OSError, ValueError):
        pass


def companion_priority() -> None:
    """In a uavq process that flies a SITL vehicle, before it runs: the same priority as the vehicle's. uavq
    is the vehicle's companion computer there: it streams the setpoints and, indoors, the mocap poses the
    EKF fuses at 50 Hz. On a lab's laptop it has a core of its own; on a 2-core CI machine beside three
    other workers it was starved until ArduPilot's EKF, fed late poses, switched lanes and its position
    jumped out of the fence (the indoor journey, in full-suite runs only)."""
    _physics_priority()


def companion_thread_priority() -> None:
    """The same, for the calling thread alone (Linux gives each thread its own nice value): a test's own
    pose relay is part of the companion computer too, and at the pytest worker's priority it was starved
    beside the vehicles (-10) and their uavq clients (-10) until ArduPilot's EKF, fed late poses, switched
    lanes during a takeoff and its position jumped out of the fence (full-suite runs only)."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), int(os.environ.get("UAVQ_SITL_NICE", "-10")))
    except (OSError, ValueError):
        pass


# Every SITL process this test process started (by its group's id, its own session's) and has not yet seen
# gone: killed at exit whatever happened (a test that raised mid-boot, a worker ending), so no vehicle outlives
# the run that flew it.
_GROUPS: dict[int, subprocess.Popen] = {}


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
        return True
    except (ProcessLookupError, PermissionError):  # (PermissionError: another user's group took the number)
        return False


def _end_group(proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> None:
    """Signal ``proc``'s whole process group and wait until no process of it is left (SIGKILL after
    ``timeout_s``): a SITL's leader can be gone while a process of its group still holds its instance (seen: a
    PX4 server alive after the suite, the next boot "PX4 server already running for instance 1")."""
    pgid = proc.pid
    for signum in (sig, signal.SIGKILL):
        try:
            os.killpg(pgid, signum)
        except ProcessLookupError:
            break
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            proc.poll()  # reaps the leader: a zombie still counts as the group's
            if not _group_alive(pgid):
                break
            time.sleep(0.02)
        else:
            continue
        break
    proc.poll()
    _GROUPS.pop(pgid, None)


@atexit.register
def _end_all_groups() -> None:
    for proc in list(_GROUPS.values()):
        _end_group(proc, signal.SIGKILL, 5.0)


def _px4_instance_free(n: int) -> bool:
    """Whether PX4's own server lock for instance ``n`` (``/tmp/px4_lock-N``, a POSIX record lock its server
    holds) is free: a PX4 this suite did not start (another run's, one left behind) holds the instance."""
    path = Path("/tmp") / f"px4_lock-{n}"
    if not path.exists():
        return True
    try:
        fd = os.open(path, os.O_RDWR)
    except OSError:
        return True
    try:
        fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        fcntl.lockf(fd, fcntl.LOCK_UN)
        return True
    except OSError:
        return False
    finally:
        os.close(fd)


def _port_free(port: int, kind: int) -> bool:
    s = socket.socket(socket.AF_INET, kind)
    try:
        s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


class Autopilot:
    """One SITL process of ``firmware`` ("ardupilot" or "px4"). ``url`` is uavq's link to it."""

    def __init__(self, firmware: str, workdir: Path, params: Optional[dict] = None,
                 speedup_factor: Optional[float] = None, home: Optional[str] = None):
        require_firmware(firmware)
        self.firmware = firmware
        self.home = home or HOME  # ArduPilot's --home LAT,LON,ALT,HEADING (PX4 SIH: its own)
        self.workdir = workdir
        self.proc: Optional[subprocess.Popen] = None
        self._lock_fd: Optional[int] = None
        self._px4_locked = False  # this vehicle holds (its share of) the machine's PX4 lock: take_px4_lock
        self.speedup = speedup_factor or speedup(firmware)
        self._params = params or {}  # boot parameters (ArduPilot: a defaults file; PX4: px4-rc.params)
        self.instance = self._take_instance()
        n = self.instance
        if firmware == "ardupilot":
            self.url, self.aux_url = f"tcp:127.0.0.1:{5760 + 10 * n}", f"tcp:127.0.0.1:{5762 + 10 * n}"
            self.truth_url = f"tcp:127.0.0.1:{5763 + 10 * n}"  # SERIAL2: uavq's SITL-truth mocap source asks SIM_STATE
        else:
            self.url, self.aux_url, self.truth_url = (f"udpin:127.0.0.1:{PX4_PORTS[link][1] + n}"
                                                      for link in ("uavq", "tests", "truth"))
        self.log_path = workdir / f"{firmware}-{n}.log"
        self.starts = 0
        self.lock_wait_s = 0.0  # how long the last start waited for the machine's PX4 lock (another run's PX4)
        #: parameters changed through :meth:`aux` since the last boot, with the values they had before
        self.changed_params: dict[str, float] = {}
        #: why the vehicle's state can no longer be put back without a fresh boot (None: it can)
        self.tainted: Optional[str] = None

    # ---- instance numbers, ports
    def _ports(self, n: int) -> list[tuple[int, int]]:
        if self.firmware == "ardupilot":
            return [(5760 + 10 * n + i, socket.SOCK_STREAM) for i in (0, 2, 3)]
        return [(base + n, socket.SOCK_DGRAM) for ports in PX4_PORTS.values() for base in ports]

    def _take_instance(self) -> int:
        LOCK_DIR.mkdir(exist_ok=True)
        for n in INSTANCES[self.firmware]:
            fd = os.open(LOCK_DIR / f"{self.firmware}-{n}.lock", os.O_RDWR | os.O_CREAT, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                continue
            if all(_port_free(p, k) for p, k in self._ports(n)) and (self.firmware != "px4" or _px4_instance_free(n)):
                self._lock_fd = fd
                return n
            os.close(fd)
        pytest.fail(f"no free {self.firmware} SITL instance number (all locked or their ports busy)")

    # ---- process
    def start(self) -> "Autopilot":
        """Start a fresh vehicle: a new battery, the same field (a battery swap when it ran before)."""
        assert self.proc is None or self.proc.poll() is not None, "still running"
        if self.proc is not None:
            _end_group(self.proc, signal.SIGKILL)  # nothing of the last boot may outlive it
        binary, parm = arducopter_paths() if self.firmware == "ardupilot" else (None, None)
        tree = px4_tree() if self.firmware == "px4" else None
        self.starts += 1
        run = self.workdir / f"{self.firmware}-run{self.starts}"
        run.mkdir()
        self.log_path.touch()
        if self.firmware == "ardupilot":
            extra = run / "uavq-test.parm"
            extra.write_text("".join(f"{k} {v}\n" for k, v in {**ARDUCOPTER_BOOT_PARAMS, **self._params}.items()))
            defaults = f"{parm},{extra}"
            argv = [str(binary), "--model", "+", "--speedup", f"{self.speedup:g}", "--defaults", defaults,
                    "--home", self.home, "--wipe", "-I", str(self.instance), "--sim-address", "127.0.0.1"]
            env = dict(os.environ)
        else:
            (run / "root").mkdir()
            argv = [str(tree / "bin" / "px4"), "-d", "-i", str(self.instance), "-w", str(run / "root"),
                    str(tree / "etc")]
            env = dict(os.environ, PX4_SIM_MODEL="sihsim_quadx", PX4_SIM_SPEED_FACTOR=f"{self.speedup:g}")
            # rcS sources px4-rc.params from the PATH after the airframe, before the estimator starts: this
            # run's own, first on the PATH, sets the boot parameters (the shared tree stays as it is). No flight
            # log (SDLOG_MODE -1): the tests read the vehicle over MAVLink, and the logger costs a tenth of a core
            (run / "params").mkdir()
            (run / "params" / "px4-rc.params").write_text(
                "".join(f"param set {k} {v}\n" for k, v in {**PX4_BOOT_PARAMS, **self._params}.items()))
            # px4-rc.mavlink the same way: the links PX4_LINKS says, as a lab sets up a companion computer's link
            (run / "params" / "px4-rc.mavlink").write_text(_px4_links())
            env["PATH"] = f"{run / 'params'}{os.pathsep}{env.get('PATH', '')}"
        self.changed_params, self.tainted = {}, None  # a fresh boot: default parameters, a full battery
        if self.firmware == "px4" and not self._px4_locked:
            t0 = time.monotonic()
            take_px4_lock()
            self.lock_wait_s = time.monotonic() - t0
            self._px4_locked = True
        for attempt in range(1, BIND_ATTEMPTS + 1):
            offset = self.log_path.stat().st_size
            with open(self.log_path, "ab") as log:
                self.proc = subprocess.Popen(argv, cwd=run, stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                                             env=env, start_new_session=True, preexec_fn=_physics_priority)
            _GROUPS[self.proc.pid] = self.proc  # (its own session: the group's id is its pid)
            try:
                self._wait_listening()
                if self.firmware == "px4":
                    self._wait_settled()
                return self
            except BaseException as exc:
                # whatever went wrong, this attempt's processes go: a retry (or the next boot) beside a live one
                # finds its instance taken
                _end_group(self.proc, signal.SIGKILL)
                # on a busy machine a restart right after a stop has once found its port not yet released
                # ("bind failed on port 5780 - Address already in use", the process exits): wait, try again
                said = self.log_path.read_bytes()[offset:]
                if not isinstance(exc, RuntimeError) or attempt == BIND_ATTEMPTS or b"Address already in use" not in said:
                    raise
                time.sleep(1.0)

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def taint(self, why: str) -> None:
        """This vehicle's state cannot be trusted to be put back (e.g. its EKF fused a glitched position):
        the next test that shares it gets a fresh boot."""
        self.tainted = why

    def _wait_listening(self, timeout_s: float = 30.0) -> None:
        """Until the process has bound its main port (TCP listen; PX4: the UDP port of uavq's link)."""
        n = self.instance
        port, kind = (self._ports(n)[0] if self.firmware == "ardupilot"  # (SERIAL0's)
                      else (PX4_PORTS["uavq"][0] + n, socket.SOCK_DGRAM))
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"{self.firmware} SITL exited with {self.proc.returncode}: {self.log_tail()}")
            if not _port_free(port, kind):
                return
            time.sleep(0.05)
        raise RuntimeError(f"{self.firmware} SITL did not open port {port} in {timeout_s:g} s: {self.log_tail()}")

    def _wait_settled(self, timeout_s: float = 30.0) -> None:
        """Until the vehicle's clock has run PX4_SETTLE_MS since its boot and, with its GPS, its estimator
        reports an absolute horizontal position (ESTIMATOR_STATUS): the event, and twice its time. uavq's
        preflight is ready 1.8-2.6 s of wall time after a PX4 SIH boot starts, while the estimate is still
        settling (0.5 m off the origin seen there); a takeoff commanded that early on a loaded CI machine once
        found it 2 m off the cell the vehicle stood over, and the geofence landed it. Measured (5 boots, the
        vehicle's own clock): EKF2 starts fusing the GPS at 2.7-2.8 s (flags 0x00e5, constant-position mode,
        to 0x03ff), and the estimate is within 0.3 m of where it then stays by 2.8 s, within 0.15 m by 3.1 s;
        10 s had cost 2.5 s of wall time per boot at 4x, about ten boots a run. A lab powers a vehicle up well
        before it flies."""
        gps = self._params.get("EKF2_GPS_CTRL", 1) != 0 and self._params.get("SYS_HAS_GPS", 1) != 0
        link = self.aux()
        try:
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                if link.request("SYSTEM_TIME").time_boot_ms >= PX4_SETTLE_MS and (
                        not gps or link.request("ESTIMATOR_STATUS").flags & HORIZONTAL_ABS == HORIZONTAL_ABS):
                    return
                time.sleep(0.1)
            raise RuntimeError(f"px4 SITL: no settled estimate within {timeout_s:g} s: {self.log_tail()}")
        finally:
            link.close()

    def kill(self) -> None:
        """SIGKILL: a dead battery or a lost link, as the ground sees it."""
        self._signal(signal.SIGKILL)

    def stop(self) -> None:
        self._signal(signal.SIGTERM)

    def _signal(self, sig: int) -> None:
        """``sig`` to the vehicle's whole process group, and wait until none of it is left (even when its
        leader has already exited)."""
        if self.proc is None:
            return
        _end_group(self.proc, sig)

    def release(self) -> None:
        self.stop()
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None
        if self._px4_locked:
            give_px4_lock()
            self._px4_locked = False

    def log_tail(self, n: int = 20) -> str:
        try:
            return " | ".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return "(no log)"

    # ---- the test's own link
    def aux(self) -> "AuxLink":
        """The test's own link. Parameters set through it are remembered, so they can be set back."""
        return AuxLink(self.aux_url, self.changed_params)


FRESH_HEARTBEAT_S = 0.5  # a HEARTBEAT this recent tells the vehicle's state now (AuxLink.state)


class AuxLink:
    """The test's own MAVLink link to an autopilot (not uavq's): parameters and the vehicle's state."""

    def __init__(self, url: str, changed: Optional[dict] = None):
        from uavq_cli.drone.protocol import mav, open_connection  # MAVLink 2, as uavq speaks it

        self.mav = mav
        self._changed = changed
        self.conn = open_connection(url, source_system=254, source_component=190, autoreconnect=False)
        self.heartbeat, self._heartbeat_at = None, 0.0  # the autopilot's latest HEARTBEAT here, and when it came
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            self.conn.mav.heartbeat_send(self.mav.MAV_TYPE_GCS, self.mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            msg = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if msg is not None and msg.autopilot != self.mav.MAV_AUTOPILOT_INVALID:
                self.conn.target_system, self.conn.target_component = msg.get_srcSystem(), msg.get_srcComponent()
                self.heartbeat, self._heartbeat_at = msg, time.monotonic()
                return
        self.conn.close()
        raise TimeoutError(f"no autopilot HEARTBEAT on the test link {url}")

    def get_param(self, name: str) -> float:
        """PARAM_REQUEST_READ, answered by the autopilot's PARAM_VALUE."""
        for _ in range(5):
            self.conn.mav.param_request_read_send(self.conn.target_system, self.conn.target_component,
                                                  name.encode(), -1)
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline:
                msg = self.conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
                if msg is not None and msg.param_id.rstrip("\x00") == name:
                    return float(msg.param_value)
        raise TimeoutError(f"the autopilot did not report {name}")

    def set_param(self, name: str, value: float) -> None:
        """PARAM_SET, confirmed by the autopilot's PARAM_VALUE echo. The value it had before is remembered
        (once per boot) so that :meth:`SharedAutopilots.get` can set it back."""
        if self._changed is not None and name not in self._changed:
            self._changed[name] = self.get_param(name)
        self._set_param(name, value)

    def restore_params(self) -> None:
        """Set back every parameter changed since the boot, each confirmed by its echo."""
        if self._changed is None:
            return
        for name, value in list(self._changed.items()):
            self._set_param(name, value)
            del self._changed[name]

    def _set_param(self, name: str, value: float) -> None:
        for _ in range(5):
            self.conn.mav.param_set_send(self.conn.target_system, self.conn.target_component, name.encode(),
                                         float(value), self.mav.MAV_PARAM_TYPE_REAL32)
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline:
                msg = self.conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
                if msg is not None and msg.param_id.rstrip("\x00") == name:
                    if abs(msg.param_value - float(value)) <= 1e-6 * max(1.0, abs(float(value))):
                        return
        raise TimeoutError(f"the autopilot did not confirm {name} = {value}")

    def state(self, timeout_s: float = 10.0, max_age_s: float = 0.0) -> dict:
        """The vehicle's own word: armed and custom mode, from its next HEARTBEAT, or from the latest one this
        link received if that came at most ``max_age_s`` ago (PX4 at 4x beats 4 times a second of wall time,
        ArduCopter at 10x 10 times: waiting for the next one on every check added up to a second a hand-over)."""
        hb = self.heartbeat if time.monotonic() - self._heartbeat_at <= max_age_s else None
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and hb is None:
            msg = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if msg is not None and msg.get_srcSystem() == self.conn.target_system and \
                    msg.autopilot != self.mav.MAV_AUTOPILOT_INVALID:
                hb = self.heartbeat = msg
                self._heartbeat_at = time.monotonic()
        if hb is None:
            raise TimeoutError("no HEARTBEAT on the test link")
        return {"armed": bool(hb.base_mode & self.mav.MAV_MODE_FLAG_SAFETY_ARMED), "custom_mode": hb.custom_mode}

    def wait_disarmed(self, timeout_s: float = 30.0) -> bool:
        """Whether the vehicle says it is disarmed within ``timeout_s``: a HEARTBEAT from the last half second
        counts (this link's own, from opening it), later ones are waited for."""
        deadline = time.monotonic() + timeout_s
        max_age_s = FRESH_HEARTBEAT_S
        while time.monotonic() < deadline:
            if not self.state(max_age_s=max_age_s)["armed"]:
                return True
            max_age_s = 0.0
        return False

    def request(self, kind: str, timeout_s: float = 10.0):
        """One message of ``kind`` from the autopilot, asked for with MAV_CMD_REQUEST_MESSAGE (the test
        link has no streams of its own)."""
        msg_id = getattr(self.mav, f"MAVLINK_MSG_ID_{kind}")
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.conn.mav.command_long_send(self.conn.target_system, self.conn.target_component,
                                            self.mav.MAV_CMD_REQUEST_MESSAGE, 0, msg_id, 0, 0, 0, 0, 0, 0)
            until = min(deadline, time.monotonic() + 1.0)
            while time.monotonic() < until:
                msg = self.conn.recv_match(type=kind, blocking=True, timeout=0.2)
                if msg is not None and msg.get_srcSystem() == self.conn.target_system:
                    return msg
        raise TimeoutError(f"the autopilot sent no {kind} when asked")

    def set_mode(self, custom_mode: int, timeout_s: float = 10.0) -> bool:
        """MAV_CMD_DO_SET_MODE to ``custom_mode`` (as HEARTBEAT reports it), confirmed by the heartbeat."""
        if custom_mode >> 16:  # PX4: main mode in byte 2, sub mode in byte 3
            main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        else:
            main, sub = custom_mode, 0
        deadline = time.monotonic() + timeout_s
        max_age_s = FRESH_HEARTBEAT_S  # the mode as the vehicle said it just now; after a command, its next word
        while time.monotonic() < deadline:
            if self.state(timeout_s=2.0, max_age_s=max_age_s)["custom_mode"] == custom_mode:
                return True
            max_age_s = 0.0
            self.conn.mav.command_long_send(self.conn.target_system, self.conn.target_component,
                                            self.mav.MAV_CMD_DO_SET_MODE, 0,
                                            self.mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub, 0, 0, 0, 0)
        return False

    def try_arm(self, timeout_s: float = 10.0) -> tuple[int, list[str]]:
        """Ask the autopilot itself to arm (its own verdict: the COMMAND_ACK result and the texts that came
        with it); a vehicle that does arm is disarmed again at once."""
        texts: list[str] = []
        deadline = time.monotonic() + timeout_s
        self.conn.mav.command_long_send(self.conn.target_system, self.conn.target_component,
                                        self.mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        result = None
        while time.monotonic() < deadline and result is None:
            msg = self.conn.recv_match(type=["COMMAND_ACK", "STATUSTEXT"], blocking=True, timeout=0.2)
            if msg is None:
                continue
            if msg.get_type() == "STATUSTEXT":
                texts.append(msg.text.rstrip("\x00"))
            elif msg.command == self.mav.MAV_CMD_COMPONENT_ARM_DISARM and msg.result != self.mav.MAV_RESULT_IN_PROGRESS:
                result = msg.result
        until = time.monotonic() + 0.5  # the texts that explain a refusal follow its ACK
        while time.monotonic() < until:
            msg = self.conn.recv_match(type="STATUSTEXT", blocking=True, timeout=0.1)
            if msg is not None:
                texts.append(msg.text.rstrip("\x00"))
        if result is None:
            raise TimeoutError("no COMMAND_ACK to the arming command")
        if result == self.mav.MAV_RESULT_ACCEPTED:
            self.conn.mav.command_long_send(self.conn.target_system, self.conn.target_component,
                                            self.mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
        return result, texts

    def close(self) -> None:
        self.conn.close()


# ESTIMATOR_STATUS flags: a horizontal velocity and an absolute horizontal position (GPS-aided)
HORIZONTAL_ABS = 0x02 | 0x10
# the flight mode each firmware boots in (HEARTBEAT custom_mode): ArduCopter STABILIZE; PX4 AUTO.LOITER
BOOT_MODE = {"ardupilot": 0, "px4": (4 << 16) | (3 << 24)}
# "over the origin", on the ground: ArduCopter lands inside the arrival radius d of cell 1,1's centre;
# PX4 SIH's landing and its estimate on the ground wander more (0.6-0.7 m seen after a landing at the
# centre), inside the 1 m fence margin its tests' rooms already allow for that (docs/drone.md)
ORIGIN_RADIUS_M = {"ardupilot": 0.3, "px4": 1.0}
# "in the room", on the ground: inside the tests' 3x2 room (ROOM_3X2) grown by half its fence margin, so that
# a takeoff's wander keeps the other half, as it does from the origin (1 m off cell 1,1 is 0.5 m outside the
# box). Where a test's flight starts in the room is uavq's own business (it takes off where the vehicle stands
# and flies to the start cell), so the tests that fly the 3x2 room or the paper's take the vehicle where the
# last one left it; a test whose room is smaller asks for the origin (``at_origin``). Each hand-over in the room
# instead of at the origin saves PX4 a boot (PX4 lands 1.6-2.8 m off the origin after most tests) and
# ArduCopter a fly-back (2.0-2.5 s each, six a run)
ROOM_3X2 = {"width": 3, "height": 2, "start": [1, 1], "goal": [3, 2]}
MIN_BATTERY_PCT = 50        # below this a shared vehicle gets a fresh battery (a fresh boot)
PX4_SETTLE_MS = 5_000       # a fresh PX4 is handed over once its clock has run this long (Autopilot._wait_settled)
# the tests' rooms are 3x2 cells of 1 m; PX4 SITL's takeoff wanders more than ArduCopter's (docs/drone.md),
# so its rooms get a 1 m fence margin
FENCE_MARGIN_M = {"ardupilot": 0.5, "px4": 1.0}
# The flight altitude per firmware (m above the floor): uavq's default 1 m, but 2 m on PX4 SIH, whose height
# estimate reads 0.5-0.7 m above the truth in flight (median over a training flight; 95th percentile 1.1-1.35 m;
# SIH's ground truth, its HIL_STATE_QUATERNION, against LOCAL_POSITION_NED from the floor taken at takeoff, on a
# loaded 2-core machine). At 1 m the vehicle flew a median 0.30 m up and touched SIH's ground while PX4 held it
# "1 m up": SIH holds a grounded vehicle still (truth velocity 0 for 24 s), PX4's land detector still says in
# air, and a move times out 1.0-1.3 m short (2 of 4 PX4 lanes in the one-battery test; once in CI, in its
# fly-policy; once in a full run, the link-loss test's first reposition). At 2 m: a median 1.45 m, never lower
# than 0.69 m in 99 % of the flight. A lab flying a barometric height this low would touch its floor too: it
# flies higher. Every PX4 session the tests make flies there (a room with levels sets its own); indoors too: in
# one full run the indoor test's second flight found its floor 1.24 m below the local origin (PX4 had said
# "horizontal position unstable" on the ground) and its first reposition stood still, 1.14 m short, for 30 s.
ALTITUDE_M = {"ardupilot": 1.0, "px4": 2.0}
# the real firmware needs its real waits (EKF convergence, pre-arm checks): a session's MAVLink settings
SITL_WAITS = {"link_timeout_s": 3.0, "heartbeat_timeout_s": 30.0, "command_timeout_s": 10.0,
              "position_timeout_s": 120.0, "prearm_timeout_s": 60.0}
# How a vehicle left away from the origin gets back there: whichever is quicker, as measured on a 2-core
# machine (the run's summary prints every boot's and fly-back's time). ArduCopter boots to ready in
# 4.6-5.5 s of wall time (EKF3 at 10x) and flies back (take off, reposition, land) in 1.4-2.1 s; PX4 SIH
# boots to ready in 1.5-2.5 s but its fly-back at 4x took 8 s, so PX4 gets a fresh boot instead.
FLY_BACK = {"ardupilot": True, "px4": False}


# How many firmware groups may fly at once on this machine, across every test run on it (two suites side
# by side included): each flying SITL takes a quarter to most of a core with its uavq client, so four at
# once on 2 cores starve the clients' control loops (moves that never arrive, missed heartbeats: seen).
SLOTS_ENV = "UAVQ_SITL_SLOTS"
SLOT_WAIT_S = 1800.0


def take_flying_slot(wait: bool) -> Optional[int]:
    """A machine-wide slot for one flying firmware group (a lock file), or None when ``wait`` is False and
    none is free. Waiting does not count against the test's SIGALRM bound (it is paused meanwhile)."""
    LOCK_DIR.mkdir(exist_ok=True)
    slots = max(1, int(os.environ.get(SLOTS_ENV) or max(2, os.cpu_count() or 2)))
    remaining_s = signal.alarm(0) if wait else 0
    deadline = time.monotonic() + SLOT_WAIT_S
    try:
        while True:
            for n in range(slots):
                fd = os.open(LOCK_DIR / f"flying-{n}.lock", os.O_RDWR | os.O_CREAT, 0o666)
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    return fd
                except BlockingIOError:
                    os.close(fd)
            if not wait:
                return None
            if time.monotonic() > deadline:
                pytest.fail(f"no free SITL flying slot in {SLOT_WAIT_S:g} s ({SLOTS_ENV}={slots})")
            time.sleep(0.5)
    finally:
        if remaining_s:
            signal.alarm(remaining_s)


# Never two PX4 SIH flying at once on this machine, across test runs too (two suites side by side): beside
# another PX4 on a loaded 2-core machine its simulated sensors miss their deadlines and its estimator or
# failsafe ends the flight (seen: an indoor journey's mocap jumping 0.37 m, two suites side by side). Within
# one run the suite already never flies two (tests/test_sitl_mocap.py); this lock is the machine's. A process
# may run several PX4 of its own (a battery-swap test beside the shared vehicle): the lock is per process.
_PX4_LOCK: dict = {"fd": None, "holders": 0}


def take_px4_lock() -> None:
    if _PX4_LOCK["holders"] == 0:
        LOCK_DIR.mkdir(exist_ok=True)
        fd = os.open(LOCK_DIR / "px4-sih.lock", os.O_RDWR | os.O_CREAT, 0o666)
        remaining_s = signal.alarm(0)  # waiting does not count against the test's SIGALRM bound
        deadline = time.monotonic() + SLOT_WAIT_S
        try:
            while True:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if time.monotonic() > deadline:
                        os.close(fd)
                        pytest.fail(f"another run's PX4 SITL held {LOCK_DIR / 'px4-sih.lock'} for {SLOT_WAIT_S:g} s")
                    time.sleep(0.5)
        finally:
            if remaining_s:
                signal.alarm(remaining_s)
        _PX4_LOCK["fd"] = fd
    _PX4_LOCK["holders"] += 1


def give_px4_lock() -> None:
    _PX4_LOCK["holders"] -= 1
    if _PX4_LOCK["holders"] == 0:
        os.close(_PX4_LOCK["fd"])  # the lock goes with the descriptor
        _PX4_LOCK["fd"] = None


def _room_config(firmware: str, url: Optional[str] = None):
    """The tests' 3x2 room on ``firmware``'s vehicle, as a session's config (uavq's defaults otherwise)."""
    from uavq_cli.config import SessionConfig

    return SessionConfig.model_validate({
        "grid": ROOM_3X2, "backend": "mavlink",
        "mavlink": {"connect": url, "fence_margin_m": FENCE_MARGIN_M[firmware], **SITL_WAITS}})


class SharedAutopilots:
    """One booted autopilot per firmware for a whole test session, handed to each test in a known state.

    :meth:`get` checks on the vehicle's own (test) link, in order: the process is alive and nothing
    tainted it; it is disarmed; ``EXTENDED_SYS_STATE`` says it is on the ground; the parameters tests
    changed are set back and read back; its mode is the boot mode; its battery is above
    ``MIN_BATTERY_PCT``; ``LOCAL_POSITION_NED`` puts it in the tests' 3x2 room (``ROOM_3X2``, its box grown by
    half the fence margin), or with ``at_origin`` within ``ORIGIN_RADIUS_M`` of the origin (if not, uavq's own
    MAVLink backend flies it to the origin and lands, and that is checked again; PX4 is booted instead). Any
    check that fails is answered by a fresh boot, never by going on. ``log`` says what was done, for the
    suite's summary."""

    def __init__(self, workdir: Path):
        self.workdir = workdir
        self.vehicles: dict[str, Autopilot] = {}
        self._fresh: dict[str, bool] = {}
        self._slots: dict[str, Optional[int]] = {}
        #: what happened to the vehicles, one line each (the suite prints it after its summary)
        self.log: list[str] = []

    def get(self, firmware: str, at_origin: bool = False, flies: bool = True) -> Autopilot:
        """``firmware``'s shared vehicle in its known state. ``flies=False``: for a test that only talks to the
        vehicle on the ground (preflight, parameters), which takes it tainted (a taint is about flying it as
        booted; it stays, and costs the next flying test its boot) and wherever it stands."""
        ap = self.vehicles.get(firmware)
        if ap is None:
            require_firmware(firmware)  # a test that will skip takes no slot
            # wait for a machine-wide flying slot, unless this process already holds one (then take a second
            # only if one is free: a process that waits while holding a slot could deadlock another)
            t0 = time.monotonic()
            self._slots[firmware] = take_flying_slot(wait=not any(v is not None for v in self._slots.values()))
            if time.monotonic() - t0 > 1.0:
                self.log.append(f"{firmware}: waited {time.monotonic() - t0:.0f} s for a flying slot")
            workdir = self.workdir / firmware
            workdir.mkdir(parents=True, exist_ok=True)
            try:
                ap = Autopilot(firmware, workdir)
            except BaseException:
                self.release(firmware)  # the slot goes back
                raise
            try:
                self._boot(ap, "first use")
            except BaseException:  # the next test boots afresh, rather than finding half a vehicle registered
                ap.release()  # its instance number and the slot go back
                self.release(firmware)
                raise
            self.vehicles[firmware] = ap
        elif not self._fresh[firmware]:
            t0 = time.monotonic()
            why = self._reset(ap, at_origin, flies)
            if why is None:
                self.log.append(f"{firmware}: reset in {time.monotonic() - t0:.1f} s")
            else:
                self._boot(ap, why)
        self._fresh[firmware] = False
        return ap

    def _boot(self, ap: Autopilot, why: str) -> None:
        t0 = time.monotonic()
        ap.stop()
        ap.lock_wait_s = 0.0
        ap.start()
        waited = f" after {ap.lock_wait_s:.0f} s for another run's PX4" if ap.lock_wait_s > 1.0 else ""
        self.log.append(f"{ap.firmware}: boot ({why}), started in {time.monotonic() - t0 - ap.lock_wait_s:.1f} s{waited}")
        self._fresh[ap.firmware] = True

    def _reset(self, ap: Autopilot, at_origin: bool, flies: bool) -> Optional[str]:
        """Put ``ap`` back in the known state; None when done, else why it needs a fresh boot."""
        if not ap.running:
            return "the process had exited"
        if ap.tainted and flies:
            return ap.tainted
        try:
            link = ap.aux()
        except (TimeoutError, OSError) as exc:
            return f"no test link: {exc}"
        try:
            if not link.wait_disarmed(30.0):
                return "still armed"
            landed = link.request("EXTENDED_SYS_STATE").landed_state
            if landed != link.mav.MAV_LANDED_STATE_ON_GROUND:
                return f"landed_state {landed}, not on the ground"
            link.restore_params()
            if not link.set_mode(BOOT_MODE[ap.firmware]):
                return "the boot mode could not be set back"
            battery = link.request("SYS_STATUS").battery_remaining
            if 0 <= battery < MIN_BATTERY_PCT:
                return f"battery at {battery} %"
            if not flies:
                self.log.append(f"{ap.firmware}: handed over for a test on the ground"
                                + (f" (tainted: {ap.tainted})" if ap.tainted else ""))
                return None
            off = self._off_origin(link, ap.firmware)
            if off is not None and not at_origin and self._in_room(link, ap.firmware):
                self.log.append(f"{ap.firmware}: handed over in the room, {off:.2f} m from the origin")
                off = None
            if off is not None and not FLY_BACK[ap.firmware]:
                return f"{off:.2f} m from the origin (a boot is quicker than flying back)"
            if off is not None:
                link.close()
                link = None
                t0 = time.monotonic()
                try:
                    self._fly_back(ap)
                except Exception as exc:  # whatever uavq said (refused, timed out): a boot puts it back
                    return f"flying back to the origin failed: {exc}"
                self.log.append(f"{ap.firmware}: flown back from {off:.2f} m off the origin in "
                                f"{time.monotonic() - t0:.1f} s")
                link = ap.aux()
                if not link.wait_disarmed(30.0):
                    return "still armed after flying back to the origin"
                off = self._off_origin(link, ap.firmware)
                if off is not None:
                    return f"{off:.2f} m from the origin after flying back"
                if not link.set_mode(BOOT_MODE[ap.firmware]):
                    return "the boot mode could not be set back after flying back"
        except (TimeoutError, OSError) as exc:
            return f"reset failed: {exc}"
        finally:
            if link is not None:
                link.close()
        return None

    @staticmethod
    def _off_origin(link: AuxLink, firmware: str) -> Optional[float]:
        """How far from the origin the vehicle says it stands (m), or None when it is close enough."""
        pos = link.request("LOCAL_POSITION_NED")
        off = (pos.x ** 2 + pos.y ** 2) ** 0.5
        return None if off <= ORIGIN_RADIUS_M[firmware] else off

    @staticmethod
    def _in_room(link: AuxLink, firmware: str) -> bool:
        """Whether the vehicle says it stands in the tests' 3x2 room, its box grown by half the fence margin."""
        from uavq_cli.drone.room import room_from_config

        pos = link.request("LOCAL_POSITION_NED")
        room = room_from_config(_room_config(firmware))
        return room.inside(*room.ned_to_grid(pos.x, pos.y), FENCE_MARGIN_M[firmware] / 2.0)

    @staticmethod
    def _fly_back(ap: Autopilot) -> None:
        """uavq's own MAVLink backend takes off, flies to cell 1,1 (the origin) and lands."""
        from uavq_cli.backend import make_backend

        cfg = _room_config(ap.firmware, ap.url)
        backend = make_backend(cfg, "mavlink", ap.url)
        try:
            backend.begin((1, 1), None)
            backend.end(land=True)
        finally:
            backend.close()

    def release(self, firmware: str) -> None:
        """Stop ``firmware``'s vehicle: no test left in this session needs it (an idle SITL still burns
        a quarter to half a core). A later :meth:`get` would boot it again."""
        ap = self.vehicles.pop(firmware, None)
        if ap is not None:
            ap.release()
            self.log.append(f"{firmware}: stopped, no test left needs it")
        slot = self._slots.pop(firmware, None)
        if slot is not None:
            os.close(slot)  # the lock goes with the descriptor

    def release_all(self) -> None:
        for firmware in list(self.vehicles):
            self.release(firmware)


# ---------------------------------------------------------------------------------------------- a team's world

EARTH_RADIUS_M = 6_378_137.0  # WGS-84's equatorial radius: metres per radian of latitude, near enough at 3 m apart


def home_offset(lat_deg: float, lon_deg: float, alt_m: float, north_m: float, east_m: float,
                heading_deg: float = 353.0) -> str:
    """ArduPilot's ``--home LAT,LON,ALT,HEADING`` ``north_m``/``east_m`` from ``lat_deg``/``lon_deg``: where a
    second SITL vehicle stands in the first one's world (a flat earth over a few metres)."""
    import math

    lat = lat_deg + math.degrees(north_m / EARTH_RADIUS_M)
    lon = lon_deg + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat_deg))))
    return f"{lat:.9f},{lon:.9f},{alt_m:g},{heading_deg:g}"


class WorldPositions(Background):
    """A vehicle's own position in the world while uavq flies it: GLOBAL_POSITION_INT streamed on the test's
    link (asked for with MAV_CMD_SET_MESSAGE_INTERVAL, which ArduPilot applies to that link alone), read on a
    thread into ``samples``: (wall time received, north m, east m, v_north m/s, v_east m/s), north and east
    from ``origin`` (LAT, LON in degrees) on a flat earth, and each sample's ``time_boot_ms`` (s) in ``boot_s``.
    A context manager; the link is closed after."""

    def __init__(self, ap: "Autopilot", origin: tuple[float, float], rate_hz: float = 10.0):
        super().__init__()
        self.link = ap.aux()
        self.origin = origin
        self.samples: list[tuple[float, float, float, float, float]] = []
        self.boot_s: list[float] = []
        m = self.link.mav
        self.link.conn.mav.command_long_send(self.link.conn.target_system, self.link.conn.target_component,
                                             m.MAV_CMD_SET_MESSAGE_INTERVAL, 0, m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                                             1e6 / rate_hz, 0, 0, 0, 0, 0)

    def ne_m(self, lat_e7: int, lon_e7: int) -> tuple[float, float]:
        import math

        lat0, lon0 = self.origin
        return (math.radians(lat_e7 / 1e7 - lat0) * EARTH_RADIUS_M,
                math.radians(lon_e7 / 1e7 - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0)))

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.link.conn.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=0.2)
            if msg is None or msg.get_srcSystem() != self.link.conn.target_system:
                continue
            self._sample(msg)

    def _sample(self, msg) -> tuple:
        n, e = self.ne_m(msg.lat, msg.lon)
        s = (time.monotonic(), n, e, msg.vx / 100.0, msg.vy / 100.0)
        self.boot_s.append(msg.time_boot_ms / 1000.0)
        self.samples.append(s)
        return s

    def _close(self) -> None:
        self.link.close()


def _taken_at(w: WorldPositions, speedup_factor: float, window_s: float = 1.0) -> list[float]:
    """When each of ``w``'s samples was taken, on the wall clock: its ``time_boot_ms`` over the vehicle's speed-up,
    plus the least (time received − that) among it and the samples received up to ``window_s`` after it. A
    sample's time received is late by however long a loaded machine kept the reading thread waiting (at 10x,
    30 ms late is 0.3 s of flight); the vehicle's clock only ever falls further behind the wall's (a slip under
    load, a freeze), so a later sample's least lateness bounds this one's, and an earlier one's does not."""
    import bisect

    received = [s[0] for s in w.samples][:len(w.boot_s)]
    offsets = [t - b / speedup_factor for t, b in zip(received, w.boot_s)]
    return [b / speedup_factor + min(offsets[i:bisect.bisect_right(received, t + window_s)])
            for i, (t, b) in enumerate(zip(received, w.boot_s))]


def closest_approach_m(a: WorldPositions, b: WorldPositions, speedup_factor: float) -> tuple[float, int]:
    """The least distance between two watched vehicles, and how many pairs it was judged on: each sample of
    either against the other's latest before it, carried forward by that one's velocity over the wall time
    between them (times the vehicles' clock speed-up: at 10x a 10 ms gap is 0.1 s of flight), samples timed by
    when they were taken (:func:`_taken_at`), not received."""
    import bisect
    import math

    best, pairs = math.inf, 0
    taken = {id(w): _taken_at(w, speedup_factor) for w in (a, b)}
    for mine, theirs in ((a, b), (b, a)):
        times = taken[id(theirs)]
        for t, (_, n, e, _, _) in zip(taken[id(mine)], mine.samples):
            i = bisect.bisect_right(times, t) - 1
            if i < 0:
                continue
            _, n2, e2, vn2, ve2 = theirs.samples[i]
            dt_s = (t - times[i]) * speedup_factor
            best = min(best, math.hypot(n - (n2 + vn2 * dt_s), e - (e2 + ve2 * dt_s)))
            pairs += 1
    return best, pairs


def freeze(ap: "Autopilot", timeout_s: float = 10.0) -> None:
    """SIGSTOP ``ap``'s process group and wait until every thread of its process has stopped (``/proc``
    says T): from then on the vehicle's clock, physics and links stand still, and every byte it sent before is
    in its readers' socket buffers (loopback TCP delivers in the sending call)."""
    pid = ap.proc.pid
    os.killpg(pid, signal.SIGSTOP)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            states = [(Path(t) / "stat").read_text().rsplit(")", 1)[1].split()[0]
                      for t in Path(f"/proc/{pid}/task").iterdir()]
        except (OSError, IndexError):
            states = []  # a thread that ended meanwhile: look again
        if states and all(s in ("T", "t") for s in states):
            return
        time.sleep(0.001)
    raise AssertionError(f"{ap.firmware} SITL {pid} did not stop within {timeout_s:g} s of SIGSTOP")


def thaw(ap: "Autopilot") -> None:
    """SIGCONT: the vehicle frozen by :func:`freeze` flies on (its clock resumes where it stood)."""
    os.killpg(ap.proc.pid, signal.SIGCONT)


class KillMidMove(WorldPositions):
    """:class:`WorldPositions` that also SIGKILLs ``ap`` the first time it is certainly mid-move, once
    :meth:`arm` is called. ``mid_move(msg, north_m, east_m)`` judges a GLOBAL_POSITION_INT sample: None, or
    what the vehicle is doing (e.g. the move it flies). On a sample it accepts, the vehicle is frozen
    (:func:`freeze`) and everything it sent up to the freeze is read; only if ``mid_move`` accepts the *last*
    of those too (where the vehicle stands, frozen) is it killed, else it is thawed and the next sample is
    judged. So the kill lands where the vehicle was seen, whatever the latency between its word and the test's
    signal (on a loaded machine that can be a whole move at 10x). ``killed`` is set once it is dead; then
    ``verdict`` holds ``mid_move``'s answer and ``kill_sample`` the last sample; ``attempts`` every freeze's
    last sample and answer. The reader stops with the link (it reads EOF after the kill), or at an error of its
    own (``error``; the vehicle is thawed first, never left frozen)."""

    def __init__(self, ap: "Autopilot", origin: tuple[float, float], mid_move, rate_hz: float = 50.0):
        super().__init__(ap, origin, rate_hz)
        self.ap, self.mid_move = ap, mid_move
        self._armed = threading.Event()
        self.killed = threading.Event()
        self.verdict, self.kill_sample, self.kill_wall = None, None, None
        self.attempts: list[tuple[tuple, object]] = []
        self.error: Optional[BaseException] = None

    def arm(self) -> None:
        self._armed.set()

    def _run(self) -> None:
        companion_thread_priority()  # the watch is as quick as uavq's own (both at the vehicles' priority)
        while not self._stop.is_set() and not self.killed.is_set():
            msg = self.link.conn.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=0.2)
            if msg is None or msg.get_srcSystem() != self.link.conn.target_system:
                continue
            s = self._sample(msg)
            try:
                if not self._armed.is_set() or self.mid_move(msg, s[1], s[2]) is None:
                    continue
                self._kill_if_mid_move(msg, s)
            except BaseException as exc:  # noqa: BLE001 - the test reads it; the vehicle flies on meanwhile
                self.error = exc
                if self.ap.running:
                    thaw(self.ap)
                return

    def _kill_if_mid_move(self, msg, s: tuple) -> None:
        """Freeze the vehicle seen mid-move on ``msg``, read its last word, and kill it or thaw it."""
        freeze(self.ap)
        try:
            last, last_s = msg, s
            while True:  # everything it sent before it stopped: the link is still until it is thawed
                more = self.link.conn.recv_match(type="GLOBAL_POSITION_INT", blocking=False)
                if more is None:
                    break
                if more.get_srcSystem() == self.link.conn.target_system:
                    last, last_s = more, self._sample(more)
            verdict = self.mid_move(last, last_s[1], last_s[2])
            self.attempts.append((last_s, verdict))
        except BaseException:
            thaw(self.ap)
            raise
        if verdict is None:
            thaw(self.ap)
            return
        self.kill_wall = time.monotonic()
        self.ap.kill()  # (SIGKILL ends a stopped process too)
        self.verdict, self.kill_sample = verdict, last_s
        self.killed.set()
