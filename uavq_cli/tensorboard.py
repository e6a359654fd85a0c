"""A session's training curves as TensorBoard scalars (``uavq export NAME --tensorboard DIR``).

One point per finished episode, its number the step axis: ``episode/steps`` (with ``episode/optimal_steps``,
the shortest path, to read it against), ``episode/return``, ``episode/epsilon`` (the ε it was flown with),
``episode/greedy_optimal`` (1 once the greedy policy is optimal after it: convergence) and
``episode/flight_time_s``. Written through tensorboardX (``pip install 'uavq[tensorboard]'``; no TensorFlow),
into one new event file under ``log_dir`` that ``tensorboard --logdir DIR`` shows: all of a session's
episodes at once (:func:`write_tensorboard`), or each as it ends during training (:class:`LiveScalars`).
"""

from __future__ import annotations

import time
from pathlib import Path

from .errors import InvalidConfig
from .training import TrainingCallback

TAGS = ("episode/steps", "episode/optimal_steps", "episode/return", "episode/epsilon", "episode/greedy_optimal",
        "episode/flight_time_s")


def scalars_of(session, e) -> dict[str, float]:
    """The scalars of finished episode ``e`` (an EpisodeSummary) of ``session``, for every tag of :data:`TAGS`."""
    return {"episode/steps": float(e.steps),
            "episode/optimal_steps": float(session.grid.shortest_path_steps(dist=session.distances)),
            "episode/return": float(e.ret), "episode/epsilon": float(session.learner.epsilon_at(e.episode)),
            "episode/greedy_optimal": 1.0 if e.greedy_optimal else 0.0,
            "episode/flight_time_s": float(e.flight_time_s)}


def _writer(log_dir: Path, name: str):
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        raise InvalidConfig("--tensorboard needs tensorboardX: pip install 'uavq[tensorboard]'") from None
    log_dir = Path(log_dir)
    if log_dir.exists() and not log_dir.is_dir():
        raise InvalidConfig(f"--tensorboard: {log_dir} is a file; give a folder")
    # the file's name has the second it was made in: a unique suffix keeps two writers in one second apart
    return SummaryWriter(logdir=str(log_dir), filename_suffix=f".uavq-{name}.{time.time_ns()}")


def _add(writer, episode: int, values: dict[str, float]) -> None:
    for tag in TAGS:
        writer.add_scalar(tag, values[tag], global_step=episode)


def write_tensorboard(session, log_dir: Path) -> tuple[Path, int]:
    """Write every finished episode's scalars as a new event file in ``log_dir``; ``(the file, scalars written)``."""
    log_dir = Path(log_dir)
    before = set(log_dir.glob("events.out.tfevents.*")) if log_dir.is_dir() else set()
    writer = _writer(log_dir, session.name)
    try:
        for e in session.episodes:
            _add(writer, int(e.episode), scalars_of(session, e))
    finally:
        writer.close()
    (path,) = set(log_dir.glob("events.out.tfevents.*")) - before
    return path, len(session.episodes) * len(TAGS)


class LiveScalars(TrainingCallback):
    """``train-episode --tensorboard DIR``: each episode's scalars written (and flushed) as it ends, so a
    running ``tensorboard --logdir DIR`` draws the curves during training. The writer opens at once (a
    missing tensorboardX is refused before any flight); :meth:`close` when training is over."""

    def __init__(self, log_dir: Path, name: str):
        self.writer = _writer(Path(log_dir), name)

    def on_episode(self, session, summary) -> None:
        _add(self.writer, int(summary.episode), scalars_of(session, summary))
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()
