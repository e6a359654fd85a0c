"""Warm starts: a new session begins from another session's learned values and model of the room.

Typically the other session was trained on the simulator and the new one flies a drone: the values and
the tried transitions carry over only if the room is the same room, so grid, start, goal, obstacles and
rewards must match (:func:`differences`). The copy is recorded in the new session's config as a
:class:`uavq_cli.config.WarmStart`, and the model is written once to its ``warm-model.json``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InvalidConfig
from .grid import format_cell
from .session import open_session, read_warm_model, verify_warm_start, warm_transition
from .storage import sha256_hex


@dataclass(frozen=True)
class WarmStartData:
    """What :func:`prepare` read from the other session: its Q-table (W, H, 4), its tried transitions
    ``(x, y, a, r, x2, y2, done)`` in the order first flown, and the provenance record."""

    q: np.ndarray
    transitions: list[tuple]
    provenance: dict


def _cells(cells) -> str:
    return " ".join(format_cell(c) for c in sorted(cells)) or "none"


def differences(src_cfg, cfg) -> list[str]:
    """What differs between the other session's room (its config) and the new config's, as phrases."""
    g, sg = cfg.grid, src_cfg.grid
    out = []
    if (g.width, g.height, g.levels) != (sg.width, sg.height, sg.levels):
        def size(c):
            return f"{c.width}x{c.height}" + ("" if c.levels is None else f"x{c.levels}")
        out.append(f"grid {size(sg)} there, {size(g)} here")
    if g.start != sg.start:
        out.append(f"start {format_cell(sg.start)} there, {format_cell(g.start)} here")
    if g.goal != sg.goal:
        out.append(f"goal {format_cell(sg.goal)} there, {format_cell(g.goal)} here")
    so, o = set(sg.obstacles), set(g.obstacles)
    if so != o:
        out.append(f"obstacles {_cells(so)} there, {_cells(o)} here")
    sr, r = src_cfg.rewards, cfg.rewards
    if (sr.goal, sr.step) != (r.goal, r.step):
        out.append(f"rewards goal {sr.goal:g}/step {sr.step:g} there, goal {r.goal:g}/step {r.step:g} here")
    return out


def _transitions(session) -> list[tuple]:
    """Every tried (cell, action) of the session, once, in the order first flown: its own warm model
    first, then its journal."""
    seen: dict[tuple, tuple] = {}
    for t in read_warm_model(session.path, session.config.warm_start):
        c, a, _r, _c2, _d = warm_transition(t)
        seen.setdefault((c, a), t)
    for rec in session.read_steps():  # (x, y[, z], a, r, x2, y2[, z2], done)
        s, a, s2 = rec.s, rec.a, rec.s2
        seen.setdefault((s, a), (*s, a, rec.r, *s2, rec.done))
    return list(seen.values())


def prepare(root: Path, other: str, cfg, new_name: str) -> WarmStartData:
    """Read session ``other`` for a warm start of a session with config ``cfg``; InvalidConfig (one line,
    naming every difference) if its room is not this one."""
    if other == new_name:
        raise InvalidConfig(f"--from-session {other}: that is the session being created; name another one")
    src = open_session(root, other)
    src.close()
    verify_warm_start(src.path, src.config)  # its own warm start is carried over too: never a damaged one
    diff = differences(src.config, cfg)
    if diff:
        raise InvalidConfig(f"--from-session {other}: not the same room ({'; '.join(diff)})")
    q = np.array(src.q)
    transitions = _transitions(src)
    import io

    buf = io.BytesIO()
    np.save(buf, q, allow_pickle=False)
    provenance = {"session": other, "path": str(src.path), "total_steps": int(src.total_steps),
                  "episodes": len(src.episodes), "transitions": len(transitions), "backend": src.config.backend,
                  "planning": src.config.planning.mode,
                  "q_sha256": sha256_hex(buf.getvalue())}
    return WarmStartData(q, transitions, provenance)
