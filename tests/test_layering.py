"""The package's layers: the core (every module outside ``uavq_cli.cli``) never imports typer or rich, so a
notebook or another tool can use it without the command line; only the CLI package does.
(tests/test_import_side_effects.py checks that importing any module changes nothing else in the process.)"""

import json
import subprocess
import sys
from pathlib import Path

from test_import_side_effects import WALK

REPO = Path(__file__).resolve().parent.parent

# Run in a fresh interpreter: this test process has long since imported typer, rich and the rest.
CORE = WALK + r"""
import json, sys
import uavq_cli

core = sorted(walk(uavq_cli.__path__, "uavq_cli.", skip={"uavq_cli.cli"}))
ui = {}
for name in core:
    before = {m for m in ("typer", "rich", "click") if m in sys.modules}
    __import__(name)
    new = sorted({m for m in ("typer", "rich", "click") if m in sys.modules} - before)
    if new:
        ui[name] = new
print(json.dumps({"core": core, "ui": ui}))
"""


def test_the_core_never_imports_typer_or_rich():
    out = subprocess.run([sys.executable, "-c", CORE], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert {"uavq_cli.session", "uavq_cli.config", "uavq_cli.summary", "uavq_cli.analysis.plots",
            "uavq_cli.drone.backend"} <= set(report["core"]), report["core"]
    assert not any(m.startswith("uavq_cli.cli") for m in report["core"])
    assert report["ui"] == {}, f"only uavq_cli.cli may import typer or rich: {report['ui']}"


def test_the_cli_is_where_typer_lives():
    """The other half: the console script's package imports typer, and reaches the heavy parts of the core
    lazily (registering every command loads no plotting and no pymavlink)."""
    code = ("import json, sys, uavq_cli.cli\nuavq_cli.cli.app\n"
            "print(json.dumps(sorted(m for m in ('typer', 'matplotlib', 'pymavlink') if m in sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60,
                         check=True).stdout
    assert json.loads(out) == ["typer"]


def test_no_module_reaches_into_another_modules_private_members():
    """`obj._name` outside ``self``/``cls`` only where this module defines ``_name`` itself (issue 21:
    integrity.py called Session._apply and _remove_leftovers and set its writable/generation fields; it
    now goes through Session.replay and Session.write_rebuilt_snapshot)."""
    import ast

    found = []
    for path in sorted((REPO / "uavq_cli").rglob("*.py")):
        tree = ast.parse(path.read_text(), str(path))
        own = set()
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                own.add(node.name)
            elif isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in ("self", "cls"):
                own.add(node.attr)
            elif isinstance(node, ast.Constant) and isinstance(node.value, str):
                own.add(node.value)  # __slots__ entries
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__")
                    and not (isinstance(node.value, ast.Name) and node.value.id in ("self", "cls"))
                    and node.attr not in own):
                found.append(f"{path.relative_to(REPO)}:{node.lineno}: .{node.attr}")
    allowed = {".__dict__"}
    found = [f for f in found if not any(f.endswith(a) for a in allowed)]
    assert not found, "private members used from another module:\n" + "\n".join(found)
