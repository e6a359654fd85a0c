"""The package's layers: the core (every module outside ``uavq_cli.cli``) never imports typer or rich, and
importing any module of uavq changes nothing in the process that imports it (environment, SIGINT handler,
matplotlib's backend): a notebook or another tool can import the core and get only what it asked for."""

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

# Imports every module of uavq_cli outside the CLI package, one at a time, and reports what each import
# changed. Run in a fresh interpreter: this test process has long since imported typer, rich and the rest.
PROBE = r"""
import importlib.util, json, os, pkgutil, signal, sys
# pymavlink's own import sets MAVLINK_DIALECT: a third party's effect, not uavq's, so it happens first;
# matplotlib is imported first so that every uavq import is checked against its backend (importing
# matplotlib itself picks none)
import matplotlib, pymavlink.mavutil
import uavq_cli

def backend():  # the stored value: matplotlib.get_backend() would itself resolve (and so pick) a backend
    return dict.__getitem__(matplotlib.rcParams, "backend")

def walk(path, prefix):  # pkgutil.walk_packages would import uavq_cli.cli itself to look inside it
    for m in pkgutil.iter_modules(path, prefix):
        if m.name != "uavq_cli.cli":
            yield m.name
            if m.ispkg:
                yield from walk(importlib.util.find_spec(m.name).submodule_search_locations, m.name + ".")

core = sorted(walk(uavq_cli.__path__, "uavq_cli."))
changed = {}
for name in core:
    env, sigint, mpl = dict(os.environ), signal.getsignal(signal.SIGINT), backend()
    __import__(name)
    what = []
    if dict(os.environ) != env:
        diff = sorted(set(os.environ.items()) ^ set(env.items()))
        what.append("os.environ: " + ", ".join(f"{k}={v}" for k, v in diff))
    if signal.getsignal(signal.SIGINT) is not sigint:
        what.append("the SIGINT handler")
    if backend() != mpl or "matplotlib.pyplot" in sys.modules:
        what.append("matplotlib's backend")
    if what:
        changed[name] = what
print(json.dumps({"core": core, "changed": changed,
                  "ui": sorted(m for m in ("typer", "rich", "click") if m in sys.modules)}))
"""

# MAVLINK20 is set on import by the flat drone modules; the drone split of issue 9 moves them into
# uavq_cli/drone/ and sets it where a link is opened. Delete these names once that has landed.
KNOWN_ENV_SETTERS = {"uavq_cli.mavlink", "uavq_cli.mavsim"}


def _probe() -> dict:
    out = subprocess.run([sys.executable, "-c", PROBE], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_the_core_never_imports_typer_or_rich_and_its_imports_change_nothing():
    report = _probe()
    assert {"uavq_cli.session", "uavq_cli.config", "uavq_cli.summary", "uavq_cli.analysis.plots"} \
        <= set(report["core"]), report["core"]
    assert report["ui"] == [], f"the core imported {report['ui']}: only uavq_cli.cli may"
    unexpected = {m: w for m, w in report["changed"].items()
                  if not (m in KNOWN_ENV_SETTERS and all(x == "os.environ: MAVLINK20=1" for x in w))}
    assert unexpected == {}, f"importing these changed the importing process: {unexpected}"


def test_the_cli_is_where_typer_lives():
    """The other half of the layering: the console script's package does import typer, and the core modules
    it drives are reached from it lazily (status imports no plotting, no pymavlink)."""
    code = ("import sys, uavq_cli.cli\n"
            "print(json.dumps(sorted(m for m in ('typer', 'matplotlib', 'pymavlink') if m in sys.modules)))")
    out = subprocess.run([sys.executable, "-c", "import json\n" + code], cwd=REPO, capture_output=True, text=True,
                         timeout=60, check=True).stdout
    assert json.loads(out) == ["typer"]
