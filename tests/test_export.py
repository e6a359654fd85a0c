"""export: a session's curves as TensorBoard scalars, read back from the event file's own bytes (its TFRecord
framing with the masked CRC-32C checked, each Event decoded by tensorboardX's protobuf classes)."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import pytest

from conftest import run_uavq
from uavq_cli.session import open_session

tbx = pytest.importorskip("tensorboardX")
from tensorboardX.proto import event_pb2  # noqa: E402


def _crc32c(data: bytes) -> int:
    crc = 0xFFFFFFFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ (0x82F63B78 if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


def _masked(data: bytes) -> int:
    c = _crc32c(data)
    return (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def read_events(path) -> list:
    """Every Event of a TensorBoard event file, each record's two CRCs checked."""
    raw, events, i = path.read_bytes(), [], 0
    while i < len(raw):
        (n,), (len_crc,) = struct.unpack_from("<Q", raw, i), struct.unpack_from("<I", raw, i + 8)
        assert len_crc == _masked(raw[i:i + 8])
        data = raw[i + 12:i + 12 + n]
        (data_crc,) = struct.unpack_from("<I", raw, i + 12 + n)
        assert data_crc == _masked(data)
        events.append(event_pb2.Event.FromString(data))
        i += 12 + n + 4
    return events


def test_export_writes_every_episodes_scalars_and_reads_back(root, tmp_path):
    assert run_uavq(root, "init", "s", "--grid", "4x3", "--seed", "5", "--epsilon-decay", "0.9").returncode == 0
    assert run_uavq(root, "train-episode", "s", "--episodes", "6", "--quiet").returncode == 0
    logdir = tmp_path / "tb"
    r = run_uavq(root, "export", "s", "--tensorboard", logdir, "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["episodes"] == 6 and out["scalars"] == 6 * len(out["tags"])
    scalars = {}
    for ev in read_events(Path(out["event_file"])):
        for v in ev.summary.value:
            scalars[(v.tag, ev.step)] = v.simple_value
    assert len(scalars) == out["scalars"]
    with open_session(root, "s") as s:
        for e in s.episodes:
            got = {tag: scalars[(tag, e.episode)] for tag in out["tags"]}
            want = {"episode/steps": e.steps, "episode/optimal_steps": 5, "episode/return": e.ret,
                    "episode/epsilon": 0.5 * 0.9 ** (e.episode - 1),
                    "episode/greedy_optimal": float(e.greedy_optimal), "episode/flight_time_s": e.flight_time_s}
            assert got == pytest.approx(want, rel=1e-6), e  # float32 in the file
    r = run_uavq(root, "export", "s", "--tensorboard", logdir)  # a second export: a second file beside it
    assert r.returncode == 0 and "tensorboard --logdir" in r.stdout
    assert len(list(logdir.glob("events.out.tfevents.*"))) == 2


def test_export_without_a_destination_or_onto_a_file_is_one_line(root, tmp_path):
    assert run_uavq(root, "init", "s").returncode == 0
    r = run_uavq(root, "export", "s")
    assert r.returncode != 0 and r.stderr.strip() == "error: say where to: --tensorboard DIR"
    (tmp_path / "f").write_text("x")
    r = run_uavq(root, "export", "s", "--tensorboard", tmp_path / "f")
    assert r.returncode != 0 and "is a file; give a folder" in r.stderr and "Traceback" not in r.stderr


def test_train_episode_writes_each_episodes_scalars_as_it_ends(root, tmp_path):
    """--tensorboard during training: one event file, each finished episode's scalars in it (the same as an
    export of the session afterwards)."""
    assert run_uavq(root, "init", "s", "--grid", "3x3", "--seed", "2").returncode == 0
    logdir = tmp_path / "live"
    r = run_uavq(root, "train-episode", "s", "--episodes", "4", "--quiet", "--tensorboard", logdir)
    assert r.returncode == 0, r.stderr
    (live,) = logdir.glob("events.out.tfevents.*")
    got = {(v.tag, ev.step): v.simple_value for ev in read_events(live) for v in ev.summary.value}
    r = run_uavq(root, "export", "s", "--tensorboard", tmp_path / "after", "--json")
    after = {(v.tag, ev.step): v.simple_value
             for ev in read_events(Path(json.loads(r.stdout)["event_file"])) for v in ev.summary.value}
    assert got == after and len(got) == 4 * 6


def test_nothing_finished_writes_no_event_file_and_says_so(root, tmp_path):
    """A session with no finished episode used to get an event file with no scalars in it (an empty run in
    TensorBoard's list), from export and from a training run that ended mid-episode alike."""
    assert run_uavq(root, "init", "s").returncode == 0
    logdir = tmp_path / "tb"
    r = run_uavq(root, "export", "s", "--tensorboard", logdir)
    assert r.returncode == 2 and r.stdout == "", (r.stdout, r.stderr)
    assert r.stderr.strip() == ("error: session 's' has no finished episode yet: nothing to export, no file written "
                                "(train it first: uavq train-episode s)")
    r = run_uavq(root, "train-episode", "s", "--max-steps", "3", "--quiet", "--tensorboard", logdir)
    assert r.returncode == 0, r.stderr
    assert f"--tensorboard: no episode finished in this run, so no event file was written to {logdir}" in r.stderr
    assert not logdir.exists() or not list(logdir.glob("events.out.tfevents.*"))
    r = run_uavq(root, "train-episode", "s", "--quiet", "--tensorboard", logdir)  # this run finishes episode 1
    assert r.returncode == 0 and "no event file" not in r.stderr, r.stderr
    (live,) = logdir.glob("events.out.tfevents.*")
    assert {ev.step for ev in read_events(live) if ev.summary.value} == {1}


def test_the_docs_tensorboard_folders_are_ignored_by_git():
    """`uavq export demo --tensorboard runs/demo` (README) left runs/ untracked in the working copy."""
    import re
    import shutil
    import subprocess

    repo = Path(__file__).resolve().parent.parent
    if shutil.which("git") is None or not (repo / ".git").exists():
        pytest.skip("not a git working copy")
    docs = [repo / "README.md", *sorted((repo / "docs").glob("*.md"))]
    folders = {m for p in docs for m in re.findall(r"--tensorboard (runs/\S+)", p.read_text())}
    assert folders, "the docs show no --tensorboard folder"
    for folder in sorted(folders):
        probe = f"{folder}/events.out.tfevents.1.uavq-demo.1"
        r = subprocess.run(["git", "check-ignore", "-q", probe], cwd=repo)
        assert r.returncode == 0, f"{probe} is not ignored by .gitignore"
