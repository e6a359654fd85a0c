"""A session's training curves as TensorBoard scalars (``uavq export NAME --tensorboard DIR``).

One point per finished episode, its number the step axis: ``episode/steps`` (with ``episode/optimal_steps``,
the shortest path, to read it against), ``episode/return``, ``episode/epsilon`` (the ε it was flown with),
``episode/greedy_optimal`` (1 once the greedy policy is optimal after it: convergence) and
``episode/flight_time_s``. Written through tensorboardX (``pip install 'uavq[tensorboard]'``; no TensorFlow),
into one new event file under ``log_dir`` that ``tensorboard --logdir DIR`` shows: all of a session's
episodes at once (:func:`write_tensorboard`), or each as it ends during training (:class:`LiveScalars`).
No episode finished, no file: an event file with no scalars would only be an empty run in TensorBoard's list.
"""

from __future__ import annotations

import time
from pathlib import Path

from .errors import InvalidConfig, UavqError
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


class NothingToExport(UavqError):
    """The session has no finished episode, so there is no scalar to write."""

    exit_code = 2


def _writer_class(log_dir: Path):
    """tensorboardX's SummaryWriter, once ``log_dir`` is known to be usable as a folder."""
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        raise InvalidConfig("--tensorboard needs tensorboardX: pip install 'uavq[tensorboard]'") from None
    log_dir = Path(log_dir)
    if log_dir.exists() and not log_dir.is_dir():
        raise InvalidConfig(f"--tensorboard: {log_dir} is a file; give a folder")
    return SummaryWriter


def _writer(log_dir: Path, name: str, writer_class=None):
    writer_class = writer_class or _writer_class(log_dir)
    # the file's name has the second it was made in: a unique suffix keeps two writers in one second apart
    return writer_class(logdir=str(log_dir), filename_suffix=f".uavq-{name}.{time.time_ns()}")


def _add(writer, episode: int, values: dict[str, float]) -> None:
    for tag in TAGS:
        writer.add_scalar(tag, values[tag], global_step=episode)


def write_tensorboard(session, log_dir: Path) -> tuple[Path, int]:
    """Write every finished episode's scalars as a new event file in ``log_dir``; ``(the file, scalars written)``."""
    log_dir = Path(log_dir)
    writer_class = _writer_class(log_dir)
    if not session.episodes:
        raise NothingToExport(f"session '{session.name}' has no finished episode yet: nothing to export, no file "
                              f"written (train it first: uavq train-episode {session.name})")
    before = set(log_dir.glob("events.out.tfevents.*")) if log_dir.is_dir() else set()
    writer = _writer(log_dir, session.name, writer_class)
    try:
        for e in session.episodes:
            _add(writer, int(e.episode), scalars_of(session, e))
    finally:
        writer.close()
    (path,) = set(log_dir.glob("events.out.tfevents.*")) - before
    return path, len(session.episodes) * len(TAGS)


class LiveScalars(TrainingCallback):
    """``train-episode --tensorboard DIR``: each episode's scalars written (and flushed) as it ends, so a
    running ``tensorboard --logdir DIR`` draws the curves during training. A missing tensorboardX or a
    file in the folder's place is refused at once, before any flight; the event file is made when the first
    episode ends (a run that finishes none writes none: ``episodes`` says how many were written).
    :meth:`close` when training is over."""

    def __init__(self, log_dir: Path, name: str):
        self.log_dir, self.name = Path(log_dir), name
        self._writer_class = _writer_class(self.log_dir)
        self.writer = None
        self.episodes = 0

    def on_episode(self, session, summary) -> None:
        if self.writer is None:
            self.writer = _writer(self.log_dir, self.name, self._writer_class)
        _add(self.writer, int(summary.episode), scalars_of(session, summary))
        self.writer.flush()
        self.episodes += 1

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
