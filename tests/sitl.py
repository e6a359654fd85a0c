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

Each instance also has a second MAVLink link for the test itself (ArduCopter SERIAL1 on TCP, PX4's
onboard-payload UDP link), so a test can set parameters and read the vehicle's own state while uavq
holds the main link.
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
import time
from pathlib import Path
from typing import Optional

import pytest

ENV_ARDUCOPTER, ENV_ARDUCOPTER_PARM, ENV_PX4 = "UAVQ_ARDUCOPTER_SITL", "UAVQ_ARDUCOPTER_PARM", "UAVQ_PX4_SITL"
SPEEDUP = {"ardupilot": 10.0, "px4": 4.0}
HOME = "-35.363261,149.165230,584,353"  # ArduPilot's test field (CMAC)
LOCK_DIR = Path(tempfile.gettempdir()) / "uavq-sitl-instances"
INSTANCES = {"ardupilot": range(1, 30), "px4": range(1, 10)}  # PX4 shares one port above instance 9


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

    def __init__(self, firmware: str, workdir: Path, ardu_params: Optional[dict] = None):
        self.firmware = firmware
        self.workdir = workdir
        self.proc: Optional[subprocess.Popen] = None
        self._lock_fd: Optional[int] = None
        self.speedup = speedup(firmware)
        self._ardu_params = ardu_params or {}
        self.instance = self._take_instance()
        n = self.instance
        if firmware == "ardupilot":
            self.url, self.aux_url = f"tcp:127.0.0.1:{5760 + 10 * n}", f"tcp:127.0.0.1:{5762 + 10 * n}"
        else:
            self.url, self.aux_url = f"udpin:127.0.0.1:{14540 + n}", f"udpin:127.0.0.1:{14030 + n}"
        self.log_path = workdir / f"{firmware}-{n}.log"
        self.starts = 0

    # ---- instance numbers, ports
    def _ports(self, n: int) -> list[tuple[int, int]]:
        if self.firmware == "ardupilot":
            return [(5760 + 10 * n + i, socket.SOCK_STREAM) for i in (0, 2, 3)]
        return [(p, socket.SOCK_DGRAM) for p in (14540 + n, 14580 + n, 18570 + n, 14030 + n, 14280 + n,
                                                 13030 + n, 13280 + n, 19450 + n)]

    def _take_instance(self) -> int:
        LOCK_DIR.mkdir(exist_ok=True)
        for n in INSTANCES[self.firmware]:
            fd = os.open(LOCK_DIR / f"{self.firmware}-{n}.lock", os.O_RDWR | os.O_CREAT, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                continue
            if all(_port_free(p, k) for p, k in self._ports(n)):
                self._lock_fd = fd
                return n
            os.close(fd)
        pytest.fail(f"no free {self.firmware} SITL instance number (all locked or their ports busy)")

    # ---- process
    def start(self) -> "Autopilot":
        """Start a fresh vehicle: a new battery, the same field (a battery swap when it ran before)."""
        assert self.proc is None or self.proc.poll() is not None, "still running"
        self.starts += 1
        run = self.workdir / f"{self.firmware}-run{self.starts}"
        run.mkdir()
        log = open(self.log_path, "ab")
        if self.firmware == "ardupilot":
            binary, parm = arducopter_paths()
            defaults = str(parm)
            if self._ardu_params:
                extra = run / "uavq-test.parm"
                extra.write_text("".join(f"{k} {v}\n" for k, v in self._ardu_params.items()))
                defaults += f",{extra}"
            argv = [str(binary), "--model", "+", "--speedup", f"{self.speedup:g}", "--defaults", defaults,
                    "--home", HOME, "--wipe", "-I", str(self.instance), "--sim-address", "127.0.0.1"]
            env = dict(os.environ)
        else:
            tree = px4_tree()
            (run / "root").mkdir()
            argv = [str(tree / "bin" / "px4"), "-d", "-i", str(self.instance), "-w", str(run / "root"),
                    str(tree / "etc")]
            env = dict(os.environ, PX4_SIM_MODEL="sihsim_quadx", PX4_SIM_SPEED_FACTOR=f"{self.speedup:g}")
        self.proc = subprocess.Popen(argv, cwd=run, stdin=subprocess.DEVNULL, stdout=log, stderr=log, env=env,
                                     start_new_session=True)
        log.close()
        self._wait_listening()
        return self

    def _wait_listening(self, timeout_s: float = 30.0) -> None:
        """Until the process has bound its main port (TCP listen / UDP bind)."""
        port, kind = self._ports(self.instance)[0 if self.firmware == "ardupilot" else 1]
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"{self.firmware} SITL exited with {self.proc.returncode}: {self.log_tail()}")
            if not _port_free(port, kind):
                return
            time.sleep(0.05)
        raise RuntimeError(f"{self.firmware} SITL did not open port {port} in {timeout_s:g} s: {self.log_tail()}")

    def kill(self) -> None:
        """SIGKILL: a dead battery or a lost link, as the ground sees it."""
        self._signal(signal.SIGKILL)

    def stop(self) -> None:
        self._signal(signal.SIGTERM)

    def _signal(self, sig: int) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        try:
            os.killpg(self.proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)

    def release(self) -> None:
        self.stop()
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    def log_tail(self, n: int = 20) -> str:
        try:
            return " | ".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return "(no log)"

    # ---- the test's own link
    def aux(self) -> "AuxLink":
        return AuxLink(self.aux_url)


class AuxLink:
    """The test's own MAVLink link to an autopilot (not uavq's): parameters and the vehicle's state."""

    def __init__(self, url: str):
        from uavq_cli.drone.protocol import mav, open_connection  # MAVLink 2, as uavq speaks it

        self.mav = mav
        self.conn = open_connection(url, source_system=254, source_component=190, autoreconnect=False)
        self.heartbeat = None
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            self.conn.mav.heartbeat_send(self.mav.MAV_TYPE_GCS, self.mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            msg = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if msg is not None and msg.autopilot != self.mav.MAV_AUTOPILOT_INVALID:
                self.conn.target_system, self.conn.target_component = msg.get_srcSystem(), msg.get_srcComponent()
                self.heartbeat = msg
                return
        self.conn.close()
        raise TimeoutError(f"no autopilot HEARTBEAT on the test link {url}")

    def set_param(self, name: str, value: float) -> None:
        """PARAM_SET, confirmed by the autopilot's PARAM_VALUE echo."""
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

    def state(self, timeout_s: float = 10.0) -> dict:
        """The vehicle's own word: armed, custom mode and, when it says, altitude above home (m)."""
        deadline = time.monotonic() + timeout_s
        hb = None
        while time.monotonic() < deadline and hb is None:
            msg = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if msg is not None and msg.get_srcSystem() == self.conn.target_system and \
                    msg.autopilot != self.mav.MAV_AUTOPILOT_INVALID:
                hb = msg
        if hb is None:
            raise TimeoutError("no HEARTBEAT on the test link")
        return {"armed": bool(hb.base_mode & self.mav.MAV_MODE_FLAG_SAFETY_ARMED), "custom_mode": hb.custom_mode}

    def wait_disarmed(self, timeout_s: float = 30.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if not self.state()["armed"]:
                return True
        return False

    def close(self) -> None:
        self.conn.close()

