"""Golden files: the bytes uavq writes and prints for a fixed set of sessions, recorded from a tree and
compared by ``tests/test_golden.py`` (issue 21: a refactor proves it changed nothing).

Each case is a list of real ``uavq`` commands run in-process against a fresh sessions root. What is kept in
``tests/golden/manifest.json``, per case: the SHA-256 of every file the session directory holds (journal,
config.json, state.json, Q-table, planning model, figures), and every command's exit code and output,
verbatim, with the root's path replaced by ``<root>``. Figures are matplotlib's bytes: they are compared
only when the matplotlib version is the one recorded (the manifest says which).

Record (only when a change is *meant* to change these bytes, and say so in the commit):

    .venv/bin/python tests/golden.py
"""

from __future__ import annotations

import hashlib
import json
import sys
import tempfile
from pathlib import Path

MANIFEST = Path(__file__).resolve().parent / "golden" / "manifest.json"

# name → the commands after `uavq`; every session is called s. Small rooms and few episodes: the point is
# every code path's bytes (noise and gusts draw from the generator; obstacles refuse moves; the planners
# rewrite the table), not long runs.
CASES: dict[str, list[list[str]]] = {
    "paper": [
        ["init", "s", "--seed", "3"],
        ["train-episode", "s", "--episodes", "12"],
        ["status", "s"], ["status", "s", "--json"], ["show-q", "s"], ["show-q", "s", "--format", "policy"],
        ["history", "s"], ["plot", "s", "--json"],
    ],
    "noisy-obstacles": [
        ["init", "s", "--grid", "6x4", "--goal", "6,2", "--obstacle", "3,2", "--obstacle", "4,3", "--seed", "11",
         "--gust", "0.05", "--noise", "0.02", "--wind", "0.1,-0.05", "--yaw", "20", "--epsilon-decay", "0.97"],
        ["train-episode", "s", "--episodes", "8"],
        ["status", "s"], ["show-q", "s", "--format", "policy"], ["plot", "s", "--json"],
    ],
    "dyna": [
        ["init", "s", "--planning", "dyna", "--planning-steps", "5", "--seed", "5"],
        ["train-episode", "s", "--episodes", "6"], ["status", "s", "--json"],
    ],
    "sweep": [
        ["init", "s", "--planning", "sweep", "--planning-steps", "0", "--seed", "2", "--epsilon", "0.1"],
        ["train-episode", "s", "--episodes", "6"], ["status", "s"],
    ],
    "sweep-n": [
        ["init", "s", "--planning", "sweep", "--planning-steps", "4", "--grid", "6x5", "--obstacle", "3,3",
         "--seed", "8"],
        ["train-episode", "s", "--episodes", "6"], ["status", "s", "--json"],
    ],
    "rmax": [
        ["init", "s", "--planning", "rmax", "--epsilon", "0"],
        ["train-episode", "s", "--until-converged"], ["status", "s"], ["show-q", "s"],
        ["fly-policy", "s"], ["plot", "s", "--json"],
    ],
    "levels": [
        ["init", "s", "--grid", "3x3x2", "--start", "1,1,1", "--goal", "3,3,2", "--obstacle", "2,2,1",
         "--seed", "4", "--noise", "0.01"],
        ["train-episode", "s", "--episodes", "6"],
        ["status", "s"], ["show-q", "s"], ["show-q", "s", "--format", "policy"], ["plot", "s", "--json"],
    ],
    "drone": [
        ["init", "s", "--backend", "mavlink", "--connect", "udpin:127.0.0.1:14550", "--origin", "2.5,-1",
         "--heading", "30", "--gps-origin", "47.397743,8.545594,489.4", "--mocap", "udp:127.0.0.1:5005",
         "--mocap-frame", "zup", "--mocap-body", "uav"],
        ["status", "s"], ["status", "s", "--json"], ["show-q", "s"],
    ],
    "drone-levels": [
        ["init", "s", "--grid", "3x3x2", "--start", "1,1,1", "--goal", "3,3,2", "--backend", "mavlink",
         "--connect", "tcp:127.0.0.1:5760"],
        ["status", "s"], ["status", "s", "--json"],
    ],
    "levels-dyna": [
        ["init", "s", "--grid", "3x3x2", "--start", "1,1,1", "--goal", "3,3,2", "--planning", "dyna",
         "--planning-steps", "3", "--seed", "6"],
        ["train-episode", "s", "--episodes", "4"], ["status", "s", "--json"],
    ],
    # the PID's integral (Ki 0 in the paper): its bound and anti-wind-up paths, with noise and a yaw
    "pid-integral": [
        ["init", "s", "--grid", "4x3", "--goal", "4,3", "--seed", "8", "--kp", "0.6", "--ki", "0.5",
         "--noise", "0.02", "--gust", "0.05", "--yaw", "35"],
        ["train-episode", "s", "--episodes", "3"], ["status", "s", "--json"],
    ],
}


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def matplotlib_version() -> str:
    import matplotlib

    return matplotlib.__version__


def run_case(name: str, root: Path) -> dict:
    """Run case ``name`` against the empty sessions root ``root``: its files' digests and its outputs."""
    from typer.testing import CliRunner

    from uavq_cli.cli import app

    runner = CliRunner()
    env = {"UAVQ_SESSIONS_DIR": str(root), "COLUMNS": "120", "NO_COLOR": "1", "TERM": "dumb"}
    outputs = []
    for args in CASES[name]:
        res = runner.invoke(app, args, env=env)
        if res.exception is not None and not isinstance(res.exception, SystemExit):
            raise res.exception
        text = (res.stdout + "\n--- stderr ---\n" + res.stderr).replace(str(root), "<root>")
        outputs.append({"args": args, "exit_code": res.exit_code, "output": text})
    files = {}
    for path in sorted((root / "s").rglob("*")):
        if path.is_file() and path.name != "lock":
            files[str(path.relative_to(root / "s"))] = _sha(path)
    return {"files": files, "outputs": outputs}


def record() -> dict:
    data = {"matplotlib": matplotlib_version(), "cases": {}}
    for name in CASES:
        with tempfile.TemporaryDirectory() as tmp:
            data["cases"][name] = run_case(name, Path(tmp))
    return data


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    MANIFEST.parent.mkdir(exist_ok=True)
    MANIFEST.write_text(json.dumps(record(), indent=1, ensure_ascii=False) + "\n")
    print(f"wrote {MANIFEST}")
