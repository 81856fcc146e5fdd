"""The controller contract: what every controller of this package is, whatever is inside (no rclpy).

A controller answers a state with a command (``feedback``), then uses the time until the next
sample (``prepare``); ``step`` does both and times them.  The RTI, the recovery state machine
and the adaptive wrapper implement it; wrappers hold the controller they wrap (composition, as
RealAIGym's ``CombinedController`` does), so the node, the lock-step loop and every benchmark
use whatever ``dp_nmpc.factory.build_controller`` returns without knowing which it is.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from enum import IntEnum, StrEnum
from typing import Any, Protocol, runtime_checkable

import numpy as np


class Status(IntEnum):
    """Outcome of one feedback; anything but OK comes with a zero command."""

    ERROR = -1        # an exception outside the controller (the node's catch-all)
    OK = 0
    QP_FAILED = 1
    NAN_STATE = 2


class Mode(StrEnum):
    """Who computes the command; ``code`` is the diagnostics' numeric ``mode`` field."""

    SWING_UP = "SWING_UP"
    HOLD = "HOLD"
    BRAKE = "BRAKE"
    IDENTIFY = "IDENTIFY"      # exciting and identifying the cell before the first swing-up

    @property
    def code(self) -> int:
        return _MODE_CODES[self]


_MODE_CODES = {Mode.SWING_UP: 0, Mode.HOLD: 1, Mode.BRAKE: 2, Mode.IDENTIFY: 3}


@dataclass(slots=True)
class Diagnostics:
    """What one update reports besides the command (times in s)."""

    status: Status = Status.OK
    mode: Mode = Mode.SWING_UP
    ref_index: int = -1
    cost: float = math.nan
    qp_iterations: int = -1
    late_preparation: bool = False
    feedback_time_s: float = 0.0       # set by whoever timed the feedback (``step``, the node)
    preparation_time_s: float = 0.0    # the preparation that followed (``step``)
    transitions: tuple[dict[str, Any], ...] = ()   # mode changes in this update {t, from, to, reason}
    adaptation: dict[str, Any] | None = None     # a finished online identification or switch (JSON)
    adopted_params: dict[str, float] | None = None   # model taken into use now (estimator follows)
    measurement_delay_samples: int | None = None     # identified now: the estimator re-stamps by it

    @property
    def solve_time_s(self) -> float:
        """One full RTI iteration: feedback + preparation."""
        return self.feedback_time_s + self.preparation_time_s

    def model_message(self, t: float) -> dict[str, Any] | None:
        """The ``/controller/model`` JSON of this update, None when it adopted no model:
        ``{t, params, source[, measurement_delay_samples]}``."""
        if self.adopted_params is None:
            return None
        a = self.adaptation or {}
        source = ("candidate switch" if a.get("event") == "switch"
                  else "startup identification" if a.get("kind") == "startup"
                  else "online identification")
        msg: dict[str, Any] = {"t": t, "params": self.adopted_params, "source": source}
        if self.measurement_delay_samples is not None:
            msg["measurement_delay_samples"] = self.measurement_delay_samples
        return msg


@dataclass
class RunRecord:
    """A controller's account of a run (JSON-able via ``as_dict``)."""

    swing_ups: int = 0
    transitions: list[dict[str, Any]] = field(default_factory=list)
    adaptations: list[dict[str, Any]] = field(default_factory=list)
    switches: list[dict[str, Any]] = field(default_factory=list)
    candidates: list[dict[str, Any]] = field(default_factory=list)
    stall_hedged_updates: int = 0     # commands hedged in stall bursts (decision 0056; the NMPC in charge)

    def as_dict(self) -> dict[str, Any]:
        return {"swing_ups": self.swing_ups, "transitions": self.transitions,
                "adaptations": self.adaptations, "switches": self.switches,
                "candidates": self.candidates, "stall_hedged_updates": self.stall_hedged_updates}


@runtime_checkable
class Controller(Protocol):
    """State (4,) [q1, q2, dq1, dq2] (rad, rad/s) at ``t`` s in, torque (2,) N m out."""

    hold_start: int    # reference node where the upright hold begins

    def feedback(self, t: float, x: np.ndarray) -> tuple[np.ndarray, Diagnostics]: ...

    def prepare(self) -> None: ...

    def step(self, t: float, x: np.ndarray) -> tuple[np.ndarray, Diagnostics]: ...

    def reset(self) -> None: ...

    def close(self) -> None: ...

    def record(self) -> RunRecord: ...


class ControllerBase:
    """``step`` and ``close`` for implementers of ``feedback`` / ``prepare`` / ``reset``."""

    def feedback(self, t: float, x: np.ndarray) -> tuple[np.ndarray, Diagnostics]:
        raise NotImplementedError

    def prepare(self) -> None:
        raise NotImplementedError

    def step(self, t: float, x: np.ndarray) -> tuple[np.ndarray, Diagnostics]:
        """Feedback, then (unless the state was unusable) preparation for the next update."""
        t0 = time.perf_counter()
        u, d = self.feedback(t, x)
        t1 = time.perf_counter()
        d.feedback_time_s = t1 - t0
        if d.status != Status.NAN_STATE:
            self.prepare()
            d.preparation_time_s = time.perf_counter() - t1
        return u, d

    def observe_torque(self, t: float, tau_nm: np.ndarray) -> None:
        """The torque (2,) N m applied over the step that ended at the sample of ``t`` s (the
        sample's measured effort), given before that sample's ``step``; a controller that
        identifies the plant uses it (nothing by default). Callers: ``getattr`` it, it is not
        part of ``Controller``."""

    def close(self) -> None:
        """Release worker processes and the like (nothing by default)."""

    def record(self) -> RunRecord:
        return RunRecord()


__all__ = ["Controller", "ControllerBase", "Diagnostics", "Mode", "RunRecord", "Status"]
