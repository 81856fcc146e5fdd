"""The composed answer path (pure library, no rclpy): one synchronous chain per sample.

ros2_control's pattern: the bridge's loop thread (``cloudpendulum.BridgeLoop``) calls
``ControlChain.answer`` with each reading: estimate (``VelocityEstimator.update``) -> controller
``feedback`` -> ``SafetySupervisor`` -> the torque to send, stamped with the sample; after the
send, ``after_send`` runs the controller's ``prepare`` for the next sample.  Nothing in it waits
for another thread, a message or a lock held elsewhere.  Each answered sample leaves one
``Sample`` record in ``records`` (a bounded deque: appends never block, the oldest is dropped if
nobody drains it) for whoever publishes the topics, off the critical path.

Start-up as the separate nodes behave: until ``go_live`` (the bridge forwards torques from the
next sample on) every sample is answered with zero torque and the controller is not called;
``go_live`` resets the controller, so its reference clock starts on the first live sample.
A rejected sample (the estimator refused it) is not answered (the bridge then holds the previous
torque, and sends zero once the command is older than its ``command_timeout_periods``), as the
estimator node publishes no /state for it.  An exception in ``feedback`` or ``prepare`` gives a
zero command (``Status.ERROR``), counted in ``errors``; a supervisor trip gives zero torque.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from dp_hardware_bridge.lockstep import follow_controller
from dp_hardware_bridge.supervisor import SafetySupervisor
from dp_nmpc.interface import Controller, Diagnostics, Status

#: Records kept for the publisher (about 1 s at 400 Hz).
RECORDS_MAX = 512


@dataclass(frozen=True, slots=True)
class Sample:
    """One answered sample, for monitoring (SI units; stamps ns)."""

    stamp_ns: int
    q_raw: np.ndarray          # (2,) rad as reported
    dq_hw: np.ndarray          # (2,) rad/s
    tau_measured: np.ndarray   # (2,) N m
    q: np.ndarray | None       # (2,) rad continuous (None: rejected by the estimator)
    dq: np.ndarray | None      # (2,) rad/s filtered
    u: np.ndarray              # (2,) N m controller output
    tau: np.ndarray            # (2,) N m the supervisor's torque (what the bridge sends)
    diagnostics: Diagnostics | None    # None before go_live (no controller call)
    preparation_time_s: float  # the preparation that set up this feedback's QP
    supervisor_status: dict[str, Any] | None   # on a change of (state, reason), else None


class ControlChain:
    """estimator -> controller -> supervisor, one call per sample (module docstring).

    estimator : object with ``update(t s, q_raw (2,), dq_hw (2,), tau (2,)) -> (q, dq)``
        (``dp_estimator.VelocityEstimator``); its ``rejected`` flag, if it has one, is honoured
    controller : a ``dp_nmpc.interface.Controller`` (from ``dp_nmpc.factory.build_controller``)
    supervisor : ``SafetySupervisor`` of the same robot and period
    wall_s : the clock of the supervisor's freshness rules (s, the samples' time base)
    """

    def __init__(self, estimator: Any, controller: Controller, supervisor: SafetySupervisor,
                 wall_s: Callable[[], float] = time.time, records_max: int = RECORDS_MAX) -> None:
        self.estimator = estimator
        self.controller = controller
        self._observe = getattr(controller, "observe_torque", None)   # looked up once, not per sample
        self._observe_q = getattr(controller, "observe_position", None)
        self.supervisor = supervisor
        self._wall = wall_s
        self.records: deque[Sample] = deque(maxlen=records_max)
        self.started = False
        self.answers = 0
        self.rejected = 0
        self.updates = 0
        self.failures = 0
        self.errors = 0
        self.preparation_time_s = 0.0
        self._prepare_due = False
        self._last_tau = np.zeros(2)
        self._sup_key: tuple[str, str] | None = None

    def go_live(self) -> None:
        """Torques reach the cell from the next sample on: start the controller's clock there."""
        self.controller.reset()
        self.started = True

    def stop(self) -> None:
        self.started = False

    def answer(self, stamp_ns: int, q_raw: Any, dq_hw: Any, tau_measured: Any
               ) -> tuple[np.ndarray, int] | None:
        """The torque (2,) N m answering the sample stamped ``stamp_ns``, and that stamp; None
        if the estimator rejected the sample."""
        t = stamp_ns * 1e-9
        q_raw = np.array(q_raw, dtype=float).reshape(2)
        dq_hw = np.array(dq_hw, dtype=float).reshape(2)
        tau_m = np.array(tau_measured, dtype=float).reshape(2)
        # the torque over the step just ended: the measured effort (the estimator node's default)
        tau_est = tau_m if math.isfinite(tau_m[0]) and math.isfinite(tau_m[1]) else self._last_tau
        q, dq = self.estimator.update(t, q_raw, dq_hw, tau_est)
        self._prepare_due = False
        if getattr(self.estimator, "rejected", False):
            self.rejected += 1
            self.records.append(Sample(stamp_ns, q_raw, dq_hw, tau_m, None, None, np.zeros(2),
                                       np.zeros(2), None, self.preparation_time_s, None))
            return None
        q, dq = np.array(q, dtype=float), np.array(dq, dtype=float)
        sup = self.supervisor
        now = self._wall()
        d: Diagnostics | None = None
        u = np.zeros(2)
        if sup.on_state(t, q, dq, now):
            tau = np.zeros(2)                    # tripped now: zero, whatever the controller says
        else:
            if self.started:
                t0 = time.perf_counter()
                try:
                    if self._observe is not None:
                        self._observe(t, tau_est)
                    if self._observe_q is not None:
                        self._observe_q(t, q_raw)
                    u, d = self.controller.feedback(t, np.concatenate([q, dq]))
                    u = np.array(u, dtype=float).reshape(2)
                except Exception:  # noqa: BLE001 - zero torque, the loop goes on
                    self.errors += 1
                    u, d = np.zeros(2), Diagnostics(Status.ERROR)
                d.feedback_time_s = time.perf_counter() - t0
                follow_controller(self.estimator, d)    # as the estimator node does
                self.updates += 1
                self.failures += int(d.status != Status.OK)
                self._prepare_due = d.status not in (Status.NAN_STATE, Status.ERROR)
            tau = sup.on_command(t, u, now)
        self._last_tau = tau
        self.answers += 1
        key = (sup.state, sup.reason)
        status = None
        if key != self._sup_key:
            self._sup_key = key
            status = sup.status()
        self.records.append(Sample(stamp_ns, q_raw, dq_hw, tau_m, q, dq, u, tau, d,
                                   self.preparation_time_s, status))
        return tau, stamp_ns

    def after_send(self) -> None:
        """The controller's preparation for the next sample (after the torque went out)."""
        if not self._prepare_due:
            return
        self._prepare_due = False
        t0 = time.perf_counter()
        try:
            self.controller.prepare()
        except Exception:  # noqa: BLE001 - the next feedback still answers (zero on failure)
            self.errors += 1
        self.preparation_time_s = time.perf_counter() - t0

    def counters(self) -> dict[str, int]:
        return {"answers": self.answers, "rejected": self.rejected, "updates": self.updates,
                "failures": self.failures, "errors": self.errors}


def diagnostics_values(s: Sample) -> dict[str, float] | None:
    """The ``/nmpc/diagnostics`` fields of ``s`` (as ``dp-nmpc`` publishes them), None before live."""
    d = s.diagnostics
    if d is None:
        return None
    fb = d.feedback_time_s
    return {"state_stamp_s": s.stamp_ns * 1e-9, "feedback_time_s": fb,
            "preparation_time_s": s.preparation_time_s, "solve_time_s": fb + s.preparation_time_s,
            "status": int(d.status), "qp_iterations": d.qp_iterations, "ref_index": d.ref_index,
            "cost": d.cost, "tau1_nm": float(s.u[0]), "tau2_nm": float(s.u[1]),
            "mode": float(d.mode.code)}


__all__ = ["ControlChain", "RECORDS_MAX", "Sample", "diagnostics_values"]
