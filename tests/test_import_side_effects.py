"""Importing uavq changes nothing outside it: every ``uavq_cli`` module leaves ``os.environ``, the SIGINT
handler and matplotlib's backend as they were.

(mavlink.py and mavsim.py used to set MAVLINK20 at import; the drone package now chooses MAVLink 2 per
connection, uavq_cli.drone.protocol.) Each check runs in a fresh interpreter, so nothing imported by an
earlier test hides a change.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

# Every module's name, importing none of them: pkgutil.walk_packages imports each package to look inside it,
# and whatever a package's import does would happen before anything is measured.
WALK = r"""
import importlib.util, pkgutil

def walk(path, prefix, skip=()):
    for m in pkgutil.iter_modules(path, prefix):
        if m.name not in skip:
            yield m.name
            if m.ispkg:
                yield from walk(importlib.util.find_spec(m.name).submodule_search_locations, m.name + ".", skip)
"""

IMPORT_ALL = r"""
import importlib, json, os
try:  # uavq_cli.env's Gymnasium sets PYGAME_HIDE_SUPPORT_PROMPT when it is imported: its effect, not uavq's
    import gymnasium
except ImportError:
    pass
try:  # and uavq_cli.env_parallel's PettingZoo sets SDL_AUDIODRIVER (on Linux) and that prompt: its own, too
    import pettingzoo
except ImportError:
    pass
before = dict(os.environ)
changed = {}

def imported(name):
    snapshot = dict(os.environ)
    importlib.import_module(name)
    diff = sorted(k for k in set(snapshot) | set(os.environ) if snapshot.get(k) != os.environ.get(k))
    if diff:
        changed[name] = diff

imported("uavq_cli")
import uavq_cli
""" + WALK + r"""
names = sorted(walk(uavq_cli.__path__, "uavq_cli."))
for name in names:
    imported(name)
print(json.dumps({"modules": names, "changed": changed}))
"""


def test_importing_every_module_leaves_the_environment_alone():
    env_keep = {"PATH", "HOME", "LANG", "SYSTEMROOT"}
    env = {k: v for k, v in os.environ.items() if k in env_keep}  # nothing pymavlink or pydantic would set
    out = subprocess.run([sys.executable, "-c", IMPORT_ALL], cwd=REPO, env=env, capture_output=True, text=True,
                         timeout=120, check=True)
    report = json.loads(out.stdout)
    assert "uavq_cli.drone.link" in report["modules"] and "uavq_cli.drone.mavsim" in report["modules"]
    assert "uavq_cli.cli.program" in report["modules"]  # the CLI too: it sets PYDANTIC_DISABLE_PLUGINS in main()
    assert report["changed"] == {}, report["changed"]


# Imports every module (matplotlib first, which by itself picks no backend) and reports any import that
# installed a SIGINT handler or chose matplotlib's backend: a notebook importing uavq keeps both its own.
SIGNALS_AND_BACKEND = r"""
import importlib, json, signal, sys
import matplotlib
import uavq_cli

def backend():  # the stored value: matplotlib.get_backend() would itself resolve (and so pick) one
    return dict.__getitem__(matplotlib.rcParams, "backend")

""" + WALK + r"""
changed = {}
for name in sorted(walk(uavq_cli.__path__, "uavq_cli.")):
    sigint, mpl = signal.getsignal(signal.SIGINT), backend()
    importlib.import_module(name)
    what = [w for w, moved in (("SIGINT handler", signal.getsignal(signal.SIGINT) is not sigint),
                               ("matplotlib backend", backend() != mpl or "matplotlib.pyplot" in sys.modules))
            if moved]
    if what:
        changed[name] = what
print(json.dumps(changed))
"""


def test_importing_every_module_leaves_the_sigint_handler_and_matplotlibs_backend_alone():
    out = subprocess.run([sys.executable, "-c", SIGNALS_AND_BACKEND], cwd=REPO, capture_output=True, text=True,
                         timeout=120, check=True)
    assert json.loads(out.stdout) == {}


def test_opening_a_link_speaks_mavlink2_without_touching_the_environment():
    """Real bytes on a real socket: the first byte of what a link sends is MAVLink 2's 0xFD."""
    code = r"""
import json, os, socket
before = dict(os.environ)
from uavq_cli.drone.protocol import mav, open_connection
sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
sink.bind(("127.0.0.1", 0))
sink.settimeout(5)
conn = open_connection(f"udpout:127.0.0.1:{sink.getsockname()[1]}", source_system=255, source_component=190)
conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE)
data, _ = sink.recvfrom(300)
conn.close()
print(json.dumps({"first_byte": data[0], "new": sorted(set(os.environ) - set(before))}))
"""
    env = {k: v for k, v in os.environ.items() if k != "MAVLINK20"}
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=60,
                         check=True)
    report = json.loads(out.stdout)
    assert report["first_byte"] == 0xFD, report
    # pymavlink's mavutil, imported when the link opens, sets its own default dialect; never MAVLINK20
    assert "MAVLINK20" not in report["new"], report


# Runs the console script's main() with ARGV and reports, at exit, which heavy packages it imported.
HEAVY_AT_EXIT = r"""
import atexit, json, sys
HEAVY = ("numpy", "matplotlib", "pymavlink")
atexit.register(lambda: sys.__stderr__.write("\nHEAVY " + json.dumps([m for m in HEAVY if m in sys.modules]) + "\n"))
sys.argv = ["uavq", *json.loads(sys.argv[1])]
from uavq_cli.cli.program import main
main()
"""


def test_help_and_version_import_neither_numpy_nor_matplotlib_nor_pymavlink():
    """`uavq --help` and `uavq --version` are what a new user runs first: they must start fast."""
    for argv in (["--help"], ["--version"], []):
        out = subprocess.run([sys.executable, "-c", HEAVY_AT_EXIT, json.dumps(argv)], cwd=REPO, capture_output=True,
                             text=True, timeout=60)
        assert out.returncode in (0, 2), out.stderr  # bare `uavq` shows the help and exits 2 (click)
        assert "Usage" in out.stdout or "uavq" in out.stdout
        heavy = json.loads(out.stderr.rsplit("HEAVY ", 1)[1])
        assert heavy == [], (argv, heavy)
