"""The typed records core modules pass each other: why a flight stopped, how training ended, what a
committed step holds. One module owns them; the journal, the CLI and the figures read the same types."""

from __future__ import annotations

from enum import Enum


class StopReason(str, Enum):
    """Why a move, or the training around it, stopped short (``MoveFailed.reason``,
    ``TrainingInterrupted.reason``). The values are the words the journal-free parts of uavq print."""

    TIMEOUT = "timeout"              # the move did not arrive inside d within the move timeout
    INTERRUPTED = "interrupted"      # Ctrl-C
    LINK_LOST = "link_lost"          # the MAVLink link went silent or closed
    POSITION_LOST = "position_lost"  # the position estimate stopped or the EKF lost its aiding
    LOW_BATTERY = "low_battery"
    FENCE = "fence"                  # the measured position left the grid's box + margin
    TAKEN_OVER = "taken_over"        # a pilot, a failsafe or a reboot took the vehicle out of uavq's mode
    FAILED = "failed"                # anything else

    def __str__(self) -> str:
        return self.value


class TrainEnd(str, Enum):
    """Why a ``train`` call returned normally."""

    EPISODES = "episodes"    # the asked-for episodes are done
    MAX_STEPS = "max_steps"  # the battery budget (--max-steps) is spent; the episode continues next time
    CONVERGED = "converged"  # the stop condition (--until-converged) held

    def __str__(self) -> str:
        return self.value
