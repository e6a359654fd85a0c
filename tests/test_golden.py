"""The golden files (tests/golden.py): every case's files and outputs byte for byte as recorded, so a
refactor proves it changed nothing. A difference names the file or the command; re-record only for a change
meant to change these bytes, and say which and why in its commit."""

import difflib
import json

import pytest
from golden import CASES, MANIFEST, matplotlib_version, run_case

RECORDED = json.loads(MANIFEST.read_text())


@pytest.mark.parametrize("name", list(CASES))
def test_the_bytes_are_the_recorded_ones(name, tmp_path):
    want = RECORDED["cases"][name]
    got = run_case(name, tmp_path)
    for w, g in zip(want["outputs"], got["outputs"]):
        assert g["args"] == w["args"]
        if g["output"] != w["output"] or g["exit_code"] != w["exit_code"]:
            diff = "\n".join(difflib.unified_diff(w["output"].splitlines(), g["output"].splitlines(), "recorded",
                                                  "now", lineterm=""))
            pytest.fail(f"uavq {' '.join(w['args'])}: exit {g['exit_code']} (recorded {w['exit_code']})\n{diff}")
    assert len(got["outputs"]) == len(want["outputs"])
    same_matplotlib = matplotlib_version() == RECORDED["matplotlib"]
    assert sorted(got["files"]) == sorted(want["files"])
    differ = [f for f, digest in want["files"].items() if got["files"][f] != digest
              and (same_matplotlib or not f.startswith("figures/"))]
    assert not differ, f"{name}: these files' bytes changed: {differ}"
