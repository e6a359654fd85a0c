"""The PID step response of one cell-to-cell move on the simulator: the paper's "before / after tuning".

The paper first flew P-only control and "experienced excessive overshoots"; it then added the derivative
term (Kp 0.8, Ki 0, Kd 0.9) until the UAV stayed inside the radius d = 0.3 m. :func:`compare` flies the
same move East from cell (1, 1) to (2, 1) under Kp alone and under the given gains, each for a fixed
window (flying on after arrival, so a late overshoot shows), and measures both responses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import ControllerConfig, SimConfig
from ..grid import cell_center_m
from ..pid import PID
from ..sim import KinematicSim, fly_sim_move

DEFAULT_DURATION_S = 10.0
STEADY_WINDOW_S = 1.0


@dataclass(frozen=True)
class StepResponse:
    """One flown step response. ``t_s`` (N,) seconds from the move's start; ``error_m`` (N,) distance to the
    target cell centre, m; ``along_m`` (N,) signed progress past the target along the move (> 0: beyond)."""

    label: str
    kp: float
    ki: float
    kd: float
    step_m: float
    radius_m: float
    t_s: np.ndarray
    error_m: np.ndarray
    along_m: np.ndarray
    overshoot_m: float
    enter_s: float | None
    settle_s: float | None
    arrive_s: float | None
    steady_state_error_m: float

    @property
    def overshoot_pct(self) -> float:
        return 100.0 * self.overshoot_m / self.step_m

    def to_dict(self) -> dict:
        """JSON-ready metrics (no curves)."""
        return {
            "label": self.label, "kp": self.kp, "ki": self.ki, "kd": self.kd,
            "overshoot_m": round(self.overshoot_m, 4), "overshoot_pct": round(self.overshoot_pct, 2),
            "enter_s": _r(self.enter_s), "settle_s": _r(self.settle_s), "arrive_s": _r(self.arrive_s),
            "steady_state_error_m": round(self.steady_state_error_m, 4),
        }


def _r(v: float | None) -> float | None:
    return None if v is None else round(v, 3)


def step_response(ctl: ControllerConfig, sim: SimConfig = SimConfig(), cell_size_m: float = 1.0,
                  duration_s: float = DEFAULT_DURATION_S, label: str = "", seed: int = 0) -> StepResponse:
    """Fly cell (1, 1) → (2, 1) for ``duration_s`` under ``ctl``'s gains on a simulator set up by ``sim``.

    ``enter_s``: first time within ``ctl.radius_m``; ``settle_s``: the time from which it stays within
    through the end of the window (None if outside at the end); ``arrive_s``: when the move controller
    counts the move as arrived (inside for ``ctl.dwell_s``); ``steady_state_error_m``: mean distance over
    the window's last second."""
    start = cell_center_m((1, 1), cell_size_m)
    target = cell_center_m((2, 1), cell_size_m)
    body = KinematicSim(sim.tau_s, start, wind_mps=(sim.wind_x_mps, sim.wind_y_mps))
    pid = PID(ctl.kp, ctl.ki, ctl.kd, ctl.max_speed_mps, ctl.integral_limit_m_s)
    noisy = sim.gust_std_mps > 0 or sim.noise_std_m > 0
    rng = np.random.default_rng(seed) if noisy else None
    move = fly_sim_move(body, pid, target, ctl, math.radians(sim.yaw_deg), rng, sim.gust_std_mps,
                        sim.noise_std_m, max_time_s=duration_s)
    traj = np.asarray(move.trajectory, dtype=np.float64)
    t = np.round(traj[:, 0] / 1000.0 * ctl.rate_hz) / ctl.rate_hz  # undo the trajectory's whole-ms truncation
    x, y = traj[:, 1] / 1000.0, traj[:, 2] / 1000.0
    error = np.hypot(target[0] - x, target[1] - y)
    ux, uy = (target[0] - start[0]) / cell_size_m, (target[1] - start[1]) / cell_size_m
    along = (x - target[0]) * ux + (y - target[1]) * uy
    inside = error <= ctl.radius_m
    enter = float(t[np.argmax(inside)]) if inside.any() else None
    settle = None
    if inside[-1]:
        outside = np.flatnonzero(~inside)
        settle = float(t[outside[-1] + 1]) if len(outside) else float(t[0])
    arrive = None
    since = None
    for ti, ok in zip(t, inside):
        if ok:
            since = ti if since is None else since
            if ti - since >= ctl.dwell_s - 1e-9:
                arrive = float(ti)
                break
        else:
            since = None
    tail = t >= t[-1] - STEADY_WINDOW_S
    return StepResponse(label=label, kp=ctl.kp, ki=ctl.ki, kd=ctl.kd, step_m=cell_size_m,
                        radius_m=ctl.radius_m, t_s=t, error_m=error, along_m=along,
                        overshoot_m=float(max(0.0, along.max())), enter_s=enter, settle_s=settle,
                        arrive_s=arrive, steady_state_error_m=float(error[tail].mean()))


def compare(ctl: ControllerConfig, sim: SimConfig = SimConfig(), cell_size_m: float = 1.0,
            duration_s: float = DEFAULT_DURATION_S) -> tuple[StepResponse, StepResponse]:
    """(P-only with ``ctl.kp``, the full ``ctl`` gains): the paper's before/after tuning pair."""
    p_only = ctl.model_copy(update={"ki": 0.0, "kd": 0.0})
    before = step_response(p_only, sim, cell_size_m, duration_s, label=f"P only (Kp={ctl.kp:g})")
    after = step_response(ctl, sim, cell_size_m, duration_s,
                          label=f"PID (Kp={ctl.kp:g}, Ki={ctl.ki:g}, Kd={ctl.kd:g})")
    return before, after
