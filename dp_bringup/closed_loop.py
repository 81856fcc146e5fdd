"""Closed loop without ROS: SimPlant -> VelocityEstimator -> controller -> SimPlant.

The same pieces the node graph runs, called directly in lock-step, for tests, benchmarks and
quick experiments.  Timing is the plant's (period, latency); the controller's own compute time
is measured but does not affect the simulated time.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

import dp_model
from dp_estimator import EstimatorConfig, VelocityEstimator
from dp_hardware_bridge.sim_plant import SimPlant


class Controller(Protocol):
    def step(self, t: float, x: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]: ...


@dataclass
class ClosedLoopLog:
    """Per-sample arrays of one run (n samples)."""

    t: np.ndarray                 # (n,) s
    x_true: np.ndarray            # (n, 4) plant state (continuous angles)
    q_meas: np.ndarray            # (n, 2) measured (wrapped, quantised) positions
    x_est: np.ndarray             # (n, 4) estimator output given to the controller
    u: np.ndarray                 # (n, 2) controller command
    status: np.ndarray            # (n,) solver status
    solve_time_s: np.ndarray      # (n,) per-update controller time (feedback + preparation)
    feedback_time_s: np.ndarray   # (n,) feedback phase only
    exception: str | None = None
    info: dict[str, Any] = field(default_factory=dict)

    def final_error(self) -> tuple[float, float]:
        """(|q1 - pi| wrapped, |q2| wrapped) of the true state at the end, rad."""
        q = self.x_true[-1, :2]
        e1 = abs(dp_model.wrap_angle(q[0] - np.pi))
        e2 = abs(dp_model.wrap_angle(q[1]))
        return float(e1), float(e2)


def run_closed_loop(plant: SimPlant, controller: Controller, duration_s: float,
                    estimator: VelocityEstimator | None = None) -> ClosedLoopLog:
    """Run ``duration_s`` of lock-step simulation; stops early on a platform exception."""
    est = estimator or VelocityEstimator(EstimatorConfig())  # controller side: its own model
    n = int(round(duration_s / plant.config.period_s))
    t = np.zeros(n)
    xt = np.zeros((n, 4))
    qm = np.zeros((n, 2))
    xe = np.zeros((n, 4))
    u = np.zeros((n, 2))
    st = np.zeros(n, dtype=int)
    ts = np.zeros(n)
    tf = np.zeros(n)
    tau_applied = np.zeros(2)
    used = 0
    for k in range(n):
        s = plant.measure()
        q, dq = est.update(s.t, s.q, s.dq, tau_applied)
        x = np.concatenate([q, dq])
        cmd, info = controller.step(s.t, x)
        ad = info.get("adaptation")
        if ad and ad.get("adopted") and hasattr(est, "set_params"):
            # The graph's /controller/model: the estimator predicts with the adopted model too.
            est.set_params(dp_model.BaseParams(**ad["params"]))
        t[k], xt[k], qm[k], xe[k], u[k] = s.t, plant.x, s.q, x, cmd
        st[k] = int(info.get("status", 0))
        ts[k] = float(info.get("solve_time_s", np.nan))
        tf[k] = float(info.get("feedback_time_s", np.nan))
        plant.step(cmd)
        tau_applied = plant.tau_applied.copy()
        used = k + 1
        if plant.exception:
            break
    k = used
    return ClosedLoopLog(t[:k], xt[:k], qm[:k], xe[:k], u[:k], st[:k], ts[:k], tf[:k],
                         exception=plant.exception)
