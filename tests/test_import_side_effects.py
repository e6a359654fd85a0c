"""Importing uavq changes nothing outside it: every ``uavq_cli`` module leaves ``os.environ`` as it was.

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

# Set by the CLI at import, on purpose, for its start-up time (uavq_cli/cli.py: pydantic's plugin
# discovery); not a drone setting. Remove it from here when the CLI sets it another way.
CLI_STARTUP_SETTINGS = {"PYDANTIC_DISABLE_PLUGINS"}

IMPORT_ALL = r"""
import importlib, json, os, pkgutil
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
names = sorted(m.name for m in pkgutil.walk_packages(uavq_cli.__path__, "uavq_cli."))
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
    changed = {name: [k for k in keys if not (name.startswith("uavq_cli.cli") and k in CLI_STARTUP_SETTINGS)]
               for name, keys in report["changed"].items()}
    assert not {name: keys for name, keys in changed.items() if keys}, report["changed"]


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
