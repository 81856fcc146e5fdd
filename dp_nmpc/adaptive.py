"""Adaptive controller: the recovering NMPC that commissions its cell online (no rclpy).

``AdaptiveController`` wraps a ``RecoveringController`` (composition) and:

1. logs every update's state estimate and command;
2. after a lost swing-up, with enough moving data logged and while braking, starts a
   commissioning work item (``commissioning.commission``: identify, and if the identified model
   is clearly better, re-plan the reference for its first gravity candidate);
3. adopts a finished result at the next update in ``BRAKE`` (the RTI is idle then): the
   candidate's ``RtiController`` is built with the identified model, the new reference and the
   adapted delay compensation and bounds; the other gravity candidates are planned meanwhile
   (``plan_alternatives``) and join when done;
4. credits each swing-up to the candidate in use and switches candidates after repeated losses
   (``candidates.next_candidate``), identifying again from the longer log while nothing works.

``executor: process`` runs the work in a child process (real time); ``inline`` runs it inside
the update and makes the result ready after its modelled compute time in simulated time
(lock-step simulation; see ``commissioning``).  Every identification is recorded in
``adaptations``; diagnostics carry each finished one once (``Diagnostics.adaptation``) and the
model taken into use (``adopted_params``), which the graph passes to the estimator.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Any

import numpy as np

from dp_model import BaseParams

from .candidates import Candidate, next_candidate
from .commissioning import (
    AdaptationConfig,
    Alternatives,
    Commissioning,
    PlannedCandidate,
    commission,
    identification_pool,
    plan_alternatives,
    warm_up,
)
from .interface import ControllerBase, Diagnostics, Mode, RunRecord
from .recovery import RecoveringController
from .rti import RtiController


class _Work:
    """A work item in flight: a child process's Future, or an inline result ready at ``ready_at``."""

    def __init__(self, pending: Future | Any, ready_at: float) -> None:
        self.pending = pending
        self.ready_at = ready_at

    def take(self, t: float, failed: Callable[[str], Any]) -> Any:
        """The result once ready at ``t``; None before; ``failed(error)`` if the work raised (a
        failed identification never stops the loop)."""
        if t < self.ready_at:
            return None
        if not isinstance(self.pending, Future):
            return self.pending
        if not self.pending.done():
            return None
        try:
            return self.pending.result()
        except Exception as e:  # noqa: BLE001
            return failed(f"{type(e).__name__}: {e}")


class AdaptiveController(ControllerBase):
    """``RecoveringController`` that identifies its cell online and re-plans (module docstring).

    Parameters
    ----------
    recovering : RecoveringController
        Swing-up, hold and brake around the shipped-model RTI (its ``rti`` is the base candidate
        and its ``params`` the model the reference was computed for).
    adaptation : AdaptationConfig
    swing_up_nodes : int or None
        The reference's swing-up length (default: the RTI's hold start).
    """

    def __init__(self, recovering: RecoveringController, adaptation: AdaptationConfig,
                 swing_up_nodes: int | None = None) -> None:
        self.inner = recovering
        self.adaptation = adaptation
        self._base_rti: RtiController = recovering.rti
        rti = self._base_rti
        self._base_nodes = int(swing_up_nodes if swing_up_nodes is not None else rti.hold_start)
        self._cap = int(math.ceil(adaptation.max_data_s / rti.config.control_period_s)) + 1
        self._pool: ProcessPoolExecutor | None = None
        self.reset()
        if adaptation.enabled:
            # Compile the fit before the run, not inside the first identification.
            if adaptation.executor == "process":
                self._pool = identification_pool()
                self._pool.submit(warm_up)
            else:
                warm_up()

    # ------------------------------------------------------------------ contract

    @property
    def hold_start(self) -> int:
        return self.inner.hold_start

    @property
    def mode(self) -> Mode | None:
        return self.inner.mode

    @property
    def rti(self) -> RtiController:
        return self.inner.rti

    def reset(self) -> None:
        self.inner.use_rti(self._base_rti)
        self.inner.reset()
        b = self._base_rti
        self.candidates = [Candidate("shipped", b.params, b.X_ref, b.U_ref, {}, rti=b)]
        self._current = 0
        self.switches: list[dict[str, Any]] = []
        self._log_t = np.zeros(self._cap)
        self._log_x = np.zeros((self._cap, 4))
        self._log_u = np.zeros((self._cap, 2))
        self._log_moving = np.zeros(self._cap, dtype=bool)
        self._moving_n = 0                 # moving samples in the log (kept, not recounted)
        self._n = 0
        self._lost_swing_ups = 0
        self._work: _Work | None = None
        self._alt_work: _Work | None = None
        self._alt_labels: list[str] = []
        self._alt_record: dict[str, Any] = {}
        self._alt_overrides: dict[str, float] = {}
        self._last_launch = -math.inf
        self.adaptations: list[dict[str, Any]] = []
        self._adopted = 0
        self._want_identification = False
        self._just_done: dict[str, Any] | None = None

    def feedback(self, t: float, x: np.ndarray) -> tuple[np.ndarray, Diagnostics]:
        on = self.adaptation.enabled
        if on:
            self._poll(t)
            self._poll_alternatives(t)
            self._maybe_switch(t)
        u, d = self.inner.feedback(t, x)
        for tr in d.transitions:
            self._credit(tr)
        if self._just_done is not None:
            d.adaptation, self._just_done = self._just_done, None    # once, for /controller/mode
            if d.adaptation.get("adopted"):
                d.adopted_params = d.adaptation["params"]
        if on:
            xa = np.asarray(x, dtype=float).reshape(-1)
            if xa.shape == (4,) and np.isfinite(xa).all():
                self._record(t, xa, u)
            self._maybe_launch(t)
        return u, d

    def prepare(self) -> None:
        self.inner.prepare()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None

    def record(self) -> RunRecord:
        r = self.inner.record()
        return dataclasses.replace(r, adaptations=self.adaptations, switches=self.switches,
                                   candidates=[c.record() for c in self.candidates])

    # ------------------------------------------------------------------ candidates

    def _credit(self, tr: dict[str, Any]) -> None:
        """A swing-up ended (-> HOLD: reached, -> BRAKE: lost): credit the candidate in use."""
        if tr["from"] != Mode.SWING_UP or tr["to"] not in (Mode.BRAKE, Mode.HOLD):
            return
        upright = tr["to"] == Mode.HOLD
        self.candidates[self._current].credit(upright)
        if upright:
            self._want_identification = False
        else:
            self._lost_swing_ups += 1

    @property
    def failing(self) -> bool:
        """The candidate in use lost its last ``switch_after_failures`` swing-ups."""
        return self.candidates[self._current].streak >= self.adaptation.switch_after_failures

    def _use_candidate(self, index: int) -> None:
        """Swing up with candidate ``index`` from the next swing-up on (called while braking)."""
        cand = self.candidates[index]
        if cand.rti is None:
            cfg = dataclasses.replace(self._base_rti.config, **cand.overrides)
            cand.rti = RtiController(cand.params, cand.X, cand.U, self._base_rti.dt, cfg)
        cand.streak = 0
        self._current = index
        self.inner.use_rti(cand.rti)

    def _maybe_switch(self, t: float) -> None:
        if (self.mode != Mode.BRAKE or not self.failing or len(self.candidates) < 2
                or self._alt_work is not None):     # the alternatives are coming: wait for them
            return
        best, again = next_candidate(self.candidates, self._current)
        if again:
            self._want_identification = True
        cur = self.candidates[self._current]
        self._use_candidate(best)
        rec = {"t": float(t), "event": "switch", "from": cur.record(), "to": self.candidates[best].label,
               "reason": f"{cur.label}: {cur.streak} lost swing-ups in a row "
                         f"({cur.successes}/{cur.tries} upright)"}
        self.switches.append(rec)
        self._just_done = {**rec, "adopted": True, "params": self.candidates[best].params.values()}

    @staticmethod
    def _candidate(label: str, c: PlannedCandidate, t: float, overrides: dict[str, float]) -> Candidate:
        source = ("online identification" if c.gravity_factor == 1.0
                  else f"online identification, gravity terms x {c.gravity_factor:g}")
        return Candidate(label, BaseParams(**c.params, provenance={"source": source, "t": float(t)}),
                         c.X, c.U, dict(overrides))

    # ------------------------------------------------------------------ the log

    def _record(self, t: float, x: np.ndarray, u: np.ndarray) -> None:
        k = self._n % self._cap
        self._log_t[k], self._log_x[k], self._log_u[k] = t, x, u
        moving = abs(x[2]) > self.adaptation.moving_rad_s or abs(x[3]) > self.adaptation.moving_rad_s
        self._moving_n += int(moving) - int(self._log_moving[k])   # the overwritten sample leaves
        self._log_moving[k] = moving
        self._n += 1

    def log_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The logged (t, x, u), oldest first (at most ``max_data_s``)."""
        n = min(self._n, self._cap)
        idx = (np.arange(self._n - n, self._n)) % self._cap
        return self._log_t[idx].copy(), self._log_x[idx].copy(), self._log_u[idx].copy()

    def _moving_s(self) -> float:
        """Logged time with some |dq| above ``moving_rad_s``, s."""
        return self._moving_n * self.rti.config.control_period_s

    # ------------------------------------------------------------------ work items

    def _run(self, t: float, fn: Callable[..., Any], *args: Any, **kw: Any) -> _Work:
        """``fn(*args, **kw)`` in the worker process (ready when done) or inline (ready after its
        modelled ``compute_s`` in simulated time)."""
        if self.adaptation.executor == "process":
            if self._pool is None:
                self._pool = identification_pool()
            return _Work(self._pool.submit(fn, *args, **kw), t)
        out = fn(*args, **kw)
        return _Work(out, t + out.compute_s)

    def _maybe_launch(self, t: float) -> None:
        """Identify after the first lost swing-up; once a model is adopted, only when the candidate
        in use keeps failing and no other candidate has succeeded more often than failed."""
        c = self.adaptation
        wanted = self._lost_swing_ups > 0 if self._adopted == 0 else self._want_identification
        if (not c.enabled or self._work is not None or self.mode != Mode.BRAKE or not wanted
                or self._adopted >= c.max_adaptations
                or len(self.adaptations) >= c.max_identifications
                or t - self._last_launch < c.min_gap_s or self._moving_s() < c.min_data_s):
            return
        self._lost_swing_ups = 0
        self._want_identification = False
        tl, xl, ul = self.log_arrays()
        base = self._base_rti
        self._last_launch = t
        self.adaptations.append({"t_launch": float(t), "state": "running"})
        self._work = self._run(t, commission, tl, xl, ul, self.rti.params, self.inner.robot.name,
                               base.config.mode, base.X_ref, base.U_ref, self._base_nodes, base.dt,
                               base.params, c, base.config, self._adopted > 0, alternatives=False)

    def _poll(self, t: float) -> None:
        """Adopt a finished commissioning (only while braking: the RTI is idle then)."""
        if self._work is None or self.mode != Mode.BRAKE:
            return
        res: Commissioning | None = self._work.take(
            t, lambda err: Commissioning(record={"identified": False, "reason": err}))
        if res is None:
            return
        self._work = None
        rec = self.adaptations[-1]
        rec.update(res.record)
        rec.update({"state": "done", "t_ready": float(t), "adopted": False})
        self._just_done = rec
        if not res.adopt:
            return
        self._adopted += 1
        first = len(self.candidates)
        ov = dict(res.nmpc_overrides)
        for j, c in enumerate(res.candidates):
            self.candidates.append(self._candidate(f"id{self._adopted}.{j}", c, t, ov))
        prev = self.candidates[self._current]
        self._use_candidate(first)
        self._want_identification = False
        self._lost_swing_ups = 0
        rec.update({"adopted": True, "candidates": len(res.candidates), "replaced": prev.record()})
        if res.pending_factors:
            self._alt_record, self._alt_overrides = rec, ov
            n = len(res.candidates)
            self._alt_labels = [f"id{self._adopted}.{n + j}" for j in range(len(res.pending_factors))]
            base = self._base_rti
            cfg = dataclasses.replace(base.config, **ov)
            self._alt_work = self._run(t, plan_alternatives, res.params, tuple(res.pending_factors),
                                       res.latency_steps, self.inner.robot.name, base.config.mode,
                                       base.X_ref, base.U_ref, self._base_nodes, base.dt, base.params,
                                       cfg, self.adaptation)

    def _poll_alternatives(self, t: float) -> None:
        if self._alt_work is None:
            return
        # A failure leaves the adopted candidate in use, without alternatives.
        out: Alternatives | None = self._alt_work.take(
            t, lambda err: Alternatives((), math.nan, 0.0, error=err))
        if out is None:
            return
        self._alt_work = None
        rec = self._alt_record
        for label, c in zip(self._alt_labels, out.candidates, strict=False):
            self.candidates.append(self._candidate(label, c, t, self._alt_overrides))
        rec["candidates"] = rec.get("candidates", 1) + len(out.candidates)
        rec["alternatives_t_ready"] = float(t)
        rec["alternatives_cpu_s"] = out.cpu_s
        rec["alternatives_compute_s"] = out.compute_s
        if out.error is not None:
            rec["alternatives_error"] = out.error


__all__ = ["AdaptiveController"]
