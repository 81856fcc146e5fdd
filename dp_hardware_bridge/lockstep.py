"""Lock-step closed loop without ROS: SimPlant -> estimator -> controller -> SimPlant (no rclpy).

The same pieces the node graph runs, called directly, for tests, benchmarks, re-planning by
simulation and quick experiments.  Timing is the plant's (period, latency); the controller's
own compute time is recorded but does not affect the simulated time.  The estimator and the
controller are passed in (``dp_bringup.closed_loop`` supplies the default estimator), so any
package below the bring-up can simulate without importing it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

import dp_model

from .sim_plant import SimPlant


class Estimator(Protocol):
    def update(self, t: float, q: np.ndarray, dq: np.ndarray, tau: np.ndarray | None
               ) -> tuple[np.ndarray, np.ndarray]: ...


class Stepper(Protocol):
    """The part of ``dp_nmpc.interface.Controller`` the loop uses; ``step`` returns (u, diagnostics
    with ``status``, ``mode``, ``feedback_time_s``, ``solve_time_s``, ``adopted_params``)."""

    def step(self, t: float, x: np.ndarray) -> tuple[np.ndarray, Any]: ...


class PerfectEstimator:
    """The sample as it is: for a plant without realism (``SimPlantConfig.ideal``)."""

    def update(self, t: float, q: np.ndarray, dq: np.ndarray, tau: np.ndarray | None
               ) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(q, dtype=float), np.asarray(dq, dtype=float)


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
    mode: np.ndarray              # (n,) mode code (0 swing-up, 1 hold, 2 brake; -1 unknown)
    exception: str | None = None
    stopped: bool = False         # ``stop`` ended the run (its last sample got no command)
    info: dict[str, Any] = field(default_factory=dict)

    def final_error(self) -> tuple[float, float]:
        """(|q1 - pi| wrapped, |q2| wrapped) of the true state at the end, rad."""
        q = self.x_true[-1, :2]
        return abs(float(dp_model.wrap_angle(q[0] - np.pi))), abs(float(dp_model.wrap_angle(q[1])))


def follow_controller(estimator: Any, d: Any) -> None:
    """What the graph's ``/controller/model`` does, in-process: the estimator predicts with the
    model the controller adopted in this update (diagnostics ``d``) and times the samples by the
    measurement delay it identified, where the estimator takes either."""
    if d.adopted_params is not None and hasattr(estimator, "set_params"):
        estimator.set_params(dp_model.BaseParams(**{k: float(v) for k, v in d.adopted_params.items()}))
    m = getattr(d, "measurement_delay_samples", None)
    if m is not None and hasattr(estimator, "set_measurement_delay"):
        estimator.set_measurement_delay(m)


def run_lockstep(plant: SimPlant, controller: Stepper, duration_s: float, estimator: Estimator,
                 stop: Callable[[float, np.ndarray], bool] | None = None) -> ClosedLoopLog:
    """Run ``duration_s`` of lock-step simulation; ends early on a platform exception, or when
    ``stop(t, x_est)`` is true for a sample (that sample is logged with a zero command)."""
    n = int(round(duration_s / plant.config.period_s))
    t = np.zeros(n)
    xt = np.zeros((n, 4))
    qm = np.zeros((n, 2))
    xe = np.zeros((n, 4))
    u = np.zeros((n, 2))
    st = np.zeros(n, dtype=int)
    ts = np.zeros(n)
    tf = np.zeros(n)
    md = np.full(n, -1, dtype=np.int8)
    tau_applied = np.zeros(2)
    used = 0
    stopped = False
    observe = getattr(controller, "observe_torque", None)
    observe_q = getattr(controller, "observe_position", None)
    for k in range(n):
        s = plant.measure()
        q, dq = estimator.update(s.t, s.q, s.dq, tau_applied)
        if observe is not None:
            observe(s.t, s.effort)
        if observe_q is not None:
            observe_q(s.t, s.q)
        x = np.concatenate([q, dq])
        t[k], xt[k], qm[k], xe[k] = s.t, plant.x, s.q, x
        used = k + 1
        if stop is not None and stop(s.t, x):
            stopped = True
            break
        cmd, d = controller.step(s.t, x)
        follow_controller(estimator, d)
        u[k] = cmd
        st[k] = int(d.status)
        ts[k] = d.solve_time_s
        tf[k] = d.feedback_time_s
        md[k] = d.mode.code
        plant.step(cmd)
        tau_applied = plant.tau_applied.copy()
        if plant.exception:
            break
    k = used
    return ClosedLoopLog(t[:k], xt[:k], qm[:k], xe[:k], u[:k], st[:k], ts[:k], tf[:k], md[:k],
                         exception=plant.exception, stopped=stopped)


__all__ = ["ClosedLoopLog", "Estimator", "PerfectEstimator", "Stepper", "follow_controller", "run_lockstep"]
