"""A session's training curves as TensorBoard scalars (``uavq export NAME --tensorboard DIR``).

One point per finished episode, its number the step axis: ``episode/steps`` (with ``episode/optimal_steps``,
the shortest path, to read it against), ``episode/return``, ``episode/epsilon`` (the ε it was flown with),
``episode/greedy_optimal`` (1 once the greedy policy is optimal after it: convergence) and
``episode/flight_time_s``. Written through tensorboardX (``pip install 'uavq[tensorboard]'``; no TensorFlow),
into one new event file under ``log_dir`` that ``tensorboard --logdir DIR`` shows.
"""

from __future__ import annotations

import time
from pathlib import Path

from .errors import InvalidConfig

TAGS = ("episode/steps", "episode/optimal_steps", "episode/return", "episode/epsilon", "episode/greedy_optimal",
        "episode/flight_time_s")


def episode_scalars(session) -> list[tuple[int, dict[str, float]]]:
    """Per finished episode, ``(episode, {tag: value})`` for every tag of :data:`TAGS`."""
    optimal = session.grid.shortest_path_steps(dist=session.distances)
    out = []
    for e in session.episodes:
        out.append((int(e.episode), {
            "episode/steps": float(e.steps), "episode/optimal_steps": float(optimal),
            "episode/return": float(e.ret), "episode/epsilon": float(session.learner.epsilon_at(e.episode)),
            "episode/greedy_optimal": 1.0 if e.greedy_optimal else 0.0,
            "episode/flight_time_s": float(e.flight_time_s)}))
    return out


def write_tensorboard(session, log_dir: Path) -> tuple[Path, int]:
    """Write the session's scalars as a new event file in ``log_dir``; ``(the file, scalars written)``."""
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        raise InvalidConfig("--tensorboard needs tensorboardX: pip install 'uavq[tensorboard]'") from None
    log_dir = Path(log_dir)
    if log_dir.exists() and not log_dir.is_dir():
        raise InvalidConfig(f"--tensorboard: {log_dir} is a file; give a folder")
    before = set(log_dir.glob("events.out.tfevents.*")) if log_dir.is_dir() else set()
    # the file's name has the second it was made in: a unique suffix keeps two exports in one second apart
    writer = SummaryWriter(logdir=str(log_dir), filename_suffix=f".uavq-{session.name}.{time.time_ns()}")
    n = 0
    try:
        for episode, values in episode_scalars(session):
            for tag in TAGS:
                writer.add_scalar(tag, values[tag], global_step=episode)
                n += 1
    finally:
        writer.close()
    (path,) = set(log_dir.glob("events.out.tfevents.*")) - before
    return path, n
