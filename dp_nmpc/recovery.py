"""Autonomous recovery around the swing-up NMPC: detect lost tracking, brake, restart (no rclpy).

``RecoveringController`` wraps an ``RtiController`` and has its interface (``feedback(t, x)``,
``prepare()``, ``step(t, x)``, ``reset()``, ``hold_start``), so the closed loop, the benchmark
and the NMPC node use it in place of the bare controller.  A small state machine decides who
computes the command:

``SWING_UP`` (code 0)
    The RTI tracks the stored swing-up reference, whose clock was (re)started when the mode was
    entered.  Tracking is lost (-> ``BRAKE``) when the wrapped position error to the reference
    (interpolated at the RTI's reference time) exceeds ``track_pos_tol_rad`` on either joint,
    or the velocity error exceeds ``track_vel_tol_rad_s``.  Once the reference time reaches the
    upright hold (``hold_start``) -> ``HOLD``.
``HOLD`` (code 1)
    The RTI stabilises the last reference node (upright).  Lost (-> ``BRAKE``) when the wrapped
    |q1 - pi| > ``hold_q1_tol_rad`` or |q2| > ``hold_q2_tol_rad``.
``BRAKE`` (code 2)
    The RTI is idle; the main joint applies the energy-removing damping law
    ``u_main = sat(-k dq_main, +-torque_limit_nm)`` (passivity: dE/dt = u_main dq_main - friction
    <= 0, so no velocity can grow beyond what the energy at the start of braking allows).  With
    ``counter_pump_amplitude_rad`` > 0 the acrobot's elbow instead tracks, by PD,
    ``q2* = -a (2/pi) atan(dq1 / counter_pump_velocity_rad_s)``: Spong's swing-up pumping with
    the sign reversed, so the elbow's motion takes energy out of the passive shoulder's swing
    (docs/decisions/0005-counter-pumping-brake.md; ``tests/test_recovery.py`` checks it settles
    faster than damping).  When the state has stayed near hanging at rest (wrapped |q1|, |q2|
    < ``settle_pos_rad``, |dq| < ``settle_vel_rad_s``) for ``settle_time_s``, the RTI is
    ``reset()`` and -> ``SWING_UP`` from the start of the reference; also once the positions
    alone have stayed that near hanging for ``settle_timeout_s`` (> 0): on a cell whose torque
    noise keeps the velocities above ``settle_vel_rad_s``, the brake never gets it to rest.
    Hanging at q1 = 2 pi k is fine: the RTI moves measured angles onto the branch of its iterate.

In every RTI mode a velocity guard (|dq| > ``velocity_guard_rad_s``) and ``max_qp_failures``
consecutive failed QPs also switch to ``BRAKE``, and with ``speed_cap_rad_s`` > 0 no command may
drive the main joint faster once |dq_main| is beyond it (u_main dq_main > 0 -> u_main = 0): a
command is held until the next one arrives, through a platform stall of up to 50 ms; a full
torque held that long at 27.5 rad/s added 0.2 J, which the brake then moved into the pendubot's
passive elbow past 50 rad/s (docs/decisions/0038-speed-cap.md).  A non-finite state gives a zero
command and no transition.  The passive joint's command is always exactly 0.0 in compliant mode.

``transitions`` lists every mode change as a dict ``{t, from, to, reason}`` (the node publishes
them on ``/controller/mode``); each update's diagnostics carry its mode and the changes it made.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from dp_model.robots import (
    MAIN_TORQUE_LIMIT_NM,
    PLATFORM_TORQUE_LIMIT_NM,
    get_robot,
    wrap_angle,
    wrap_float,
)
from dp_model.settings import check_settings, from_mapping, setting
from dp_reference.rescale import reference_at

from .config import check_fields
from .interface import ControllerBase, Diagnostics, Mode, RunRecord, Status
from .rti import RtiController

SWING_UP, HOLD, BRAKE = Mode.SWING_UP, Mode.HOLD, Mode.BRAKE


@dataclass(frozen=True)
class RecoveryConfig:
    """Thresholds and gains of the recovery state machine (SI units: rad, rad/s, s, N m)."""

    torque_limit_nm: float = setting(MAIN_TORQUE_LIMIT_NM, "brake torque bound on the main joint",
                                     unit="N m", min=0.0, max=PLATFORM_TORQUE_LIMIT_NM)
    brake_gain_nm_s: float = setting(0.01, "k of the damping brake u_main = -k dq_main", unit="N m s",
                                     min=0.0)
    hold_q1_tol_rad: float = setting(0.5, "HOLD lost: wrapped |q1 - pi| beyond this", unit="rad", min=0.0)
    hold_q2_tol_rad: float = setting(0.6, "HOLD lost: wrapped |q2| beyond this", unit="rad", min=0.0)
    track_pos_tol_rad: float = setting(0.8, "SWING_UP lost: wrapped position error to the reference "
                                       "beyond this", unit="rad", min=0.0)
    track_vel_tol_rad_s: float = setting(12.0, "SWING_UP lost: velocity error to the reference beyond "
                                         "this", unit="rad/s", min=0.0)
    velocity_guard_rad_s: float = setting(40.0, "any RTI mode: |dq| beyond this brakes", unit="rad/s",
                                          min=0.0)
    max_qp_failures: int = setting(20, "consecutive failed QPs in an RTI mode before braking", min=0)
    settle_pos_rad: float = setting(0.1, "'hanging': wrapped |q1|, |q2| below this", unit="rad", min=0.0)
    settle_vel_rad_s: float = setting(0.3, "'at rest': |dq1|, |dq2| below this", unit="rad/s", min=0.0)
    settle_time_s: float = setting(0.3, "hanging at rest this long, then SWING_UP", unit="s", min=0.0)
    settle_timeout_s: float = setting(
        0.0, "hanging (positions within settle_pos_rad) this long without coming to rest: SWING_UP "
        "anyway, the motion left is the cell's own torque noise (0: off; "
        "docs/decisions/0027-settle-timeout.md)", unit="s", min=0.0)
    min_brake_s: float = setting(0.0, "stay in BRAKE at least this long", unit="s", min=0.0)
    counter_pump_amplitude_rad: float = setting(
        0.0, "acrobot brake: amplitude a of the elbow target q2* = -a (2/pi) atan(dq1 / v); 0: plain "
        "damping (docs/decisions/0005-counter-pumping-brake.md)", unit="rad", min=0.0)
    counter_pump_velocity_rad_s: float = setting(2.0, "counter-pumping: shoulder speed scale v of the "
                                                 "atan", unit="rad/s", min=0.0)
    counter_pump_kp_nm_rad: float = setting(0.03, "counter-pumping: stiffness of the elbow's PD",
                                            unit="N m/rad", min=0.0)
    counter_pump_kd_nm_s: float = setting(0.002, "counter-pumping: damping of the elbow's PD",
                                          unit="N m s/rad", min=0.0)
    full_brake_above_rad_s: float = setting(0.0, "|dq_main| beyond this: full torque against it "
                                            "(0: off)", unit="rad/s", min=0.0)
    speed_cap_rad_s: float = setting(0.0, "any RTI mode: beyond this |dq_main| a command that would "
                                     "drive the main joint faster is cut to 0 (0: off)", unit="rad/s",
                                     min=0.0)
    hold_stuck_s: float = setting(0.0, "HOLD lost: outside the upright box this long (0: off)", unit="s",
                                  min=0.0)
    hold_box_rad: float = setting(0.2, "upright box of hold_stuck_s: wrapped |q1 - pi| and |q2| below "
                                  "this (the organisers' uptime box)", unit="rad", min=0.0)

    def __post_init__(self) -> None:
        check_settings(self)
        for f in fields(self):          # the schema checks ranges; a number must also be finite
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"RecoveryConfig.{f.name} must be a finite number >= 0, got {v!r}")

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> RecoveryConfig:
        check_fields(cls, values, "RecoveryConfig: unknown field(s)")
        return from_mapping(cls, values)


def brake_command(config: RecoveryConfig, robot: Any, x: np.ndarray) -> np.ndarray:
    """The ``BRAKE`` command for state ``x``: damping (or acrobot counter-pumping) on ``robot``'s
    main joint, saturated; passive exactly 0.  No RTI needed (the startup identification brakes
    with it before any controller tracks)."""
    c = config
    a = robot.active
    u = np.zeros(2)
    if c.counter_pump_amplitude_rad > 0.0 and a == 1:
        q2_target = -c.counter_pump_amplitude_rad * (2.0 / math.pi) * math.atan(
            float(x[2]) / max(c.counter_pump_velocity_rad_s, 1e-6))
        e = float(wrap_angle(float(x[1]) - q2_target))
        v = -c.counter_pump_kp_nm_rad * e - c.counter_pump_kd_nm_s * float(x[3])
    else:
        v = -c.brake_gain_nm_s * float(x[2 + a])
    if c.full_brake_above_rad_s > 0.0 and abs(float(x[2 + a])) > c.full_brake_above_rad_s:
        v = -math.copysign(c.torque_limit_nm, float(x[2 + a]))   # keep far from 50 rad/s
    u[a] = min(max(v, -c.torque_limit_nm), c.torque_limit_nm)
    return u


class RecoveringController(ControllerBase):
    """``RtiController`` + recovery state machine (see the module docstring).

    Parameters
    ----------
    rti : RtiController
        The swing-up/hold tracking controller; its reference must start hanging at rest.
    robot : str
        "acrobot" or "pendubot" (which joint the brake drives); default: the RTI config's.
    config : RecoveryConfig
    start_mode : str or None
        Mode of the first update; None: SWING_UP if the first state is hanging at rest
        (``settle_pos_rad``, ``settle_vel_rad_s``), else BRAKE.
    """

    def __init__(self, rti: RtiController, robot: str | None = None,
                 config: RecoveryConfig | None = None, start_mode: str | None = None) -> None:
        self.rti = rti
        self.robot = get_robot(robot or rti.config.robot)
        self.config = config or RecoveryConfig()
        if start_mode not in (None, SWING_UP, BRAKE):
            raise ValueError(f"start_mode must be None, {SWING_UP!r} or {BRAKE!r}, got {start_mode!r}")
        self.start_mode = start_mode
        self.use_rti(rti)
        self.reset()

    def use_rti(self, rti: RtiController) -> None:
        """Track with ``rti`` (its reference, hold start and node spacing) from now on."""
        self.rti = rti
        self.hold_start = rti.hold_start
        self._Xref = rti.X_ref
        self._dt = rti.dt

    # ------------------------------------------------------------------ state

    def reset(self) -> None:
        """Back to the state before the first update (the start mode is decided again)."""
        self.mode: Mode | None = None
        self.transitions: list[dict[str, Any]] = []
        self._settled_since: float | None = None
        self._hanging_since: float | None = None
        self._off_upright_since: float | None = None
        self._brake_since = -math.inf
        self._qp_fail_run = 0
        self._last_mode_rti = False
        self.swing_ups = 0
        self.rti.reset()

    def _enter(self, t: float, mode: Mode, reason: str) -> None:
        self.transitions.append({"t": float(t), "from": None if self.mode is None else str(self.mode),
                                 "to": str(mode), "reason": reason})
        self.mode = mode
        self._off_upright_since = None
        if mode == BRAKE:
            self._brake_since = t
            self._settled_since = self._hanging_since = None
        elif mode == SWING_UP:
            self.rti.reset()          # the reference clock restarts at this update
            self.swing_ups += 1
        self._qp_fail_run = 0

    # The mode checks run in every feedback: on floats, as numpy reductions on 2-vectors cost
    # microseconds each there.
    def _hanging(self, x: np.ndarray) -> bool:
        tol = self.config.settle_pos_rad
        return abs(wrap_float(float(x[0]))) < tol and abs(wrap_float(float(x[1]))) < tol

    def _at_rest(self, x: np.ndarray) -> bool:
        tol = self.config.settle_vel_rad_s
        return self._hanging(x) and abs(float(x[2])) < tol and abs(float(x[3])) < tol

    def reference_state(self, t: float) -> np.ndarray:
        """Reference state (4,) at the RTI's reference time ``t - t0`` (interpolated)."""
        t0 = self.rti.t0
        return reference_at(self._Xref, self._dt, 0.0 if t0 is None else t - t0)

    def _check(self, t: float, x: np.ndarray) -> None:
        """Mode transitions for the state ``x`` measured at ``t`` (before the command)."""
        c = self.config
        if self.mode is None:
            start = self.start_mode or (SWING_UP if self._at_rest(x) else BRAKE)
            self._enter(t, start, "start")
            return
        if self.mode in (SWING_UP, HOLD):
            vmax = max(abs(float(x[2])), abs(float(x[3])))
            if vmax > c.velocity_guard_rad_s:
                self._enter(t, BRAKE, f"velocity guard |dq| = {vmax:.1f} rad/s")
                return
            if self._qp_fail_run >= c.max_qp_failures:
                self._enter(t, BRAKE, f"{self._qp_fail_run} failed QPs in a row")
                return
        if self.mode == SWING_UP:
            if self.rti.t0 is not None and self.rti.reference_index(t) >= self.hold_start:
                self._enter(t, HOLD, "reference reached the upright hold")
            else:
                r = self.reference_state(t).tolist()
                xs = x.tolist()
                ep = max(abs(wrap_float(xs[0] - r[0])), abs(wrap_float(xs[1] - r[1])))
                ev = max(abs(xs[2] - r[2]), abs(xs[3] - r[3]))
                if ep > c.track_pos_tol_rad or ev > c.track_vel_tol_rad_s:
                    self._enter(t, BRAKE, f"tracking lost: position error {ep:.2f} rad, "
                                          f"velocity error {ev:.1f} rad/s")
                    return
        if self.mode == HOLD:
            e1 = abs(float(wrap_angle(x[0] - math.pi)))
            e2 = abs(float(wrap_angle(x[1])))
            if e1 > c.hold_q1_tol_rad or e2 > c.hold_q2_tol_rad:
                self._enter(t, BRAKE, f"upright lost: |q1 - pi| = {e1:.2f}, |q2| = {e2:.2f} rad")
                return
            if c.hold_stuck_s > 0.0:
                if e1 < c.hold_box_rad and e2 < c.hold_box_rad:
                    self._off_upright_since = None
                elif self._off_upright_since is None:
                    self._off_upright_since = t
                elif t - self._off_upright_since >= c.hold_stuck_s - 1e-9:
                    self._enter(t, BRAKE, f"not back upright for {t - self._off_upright_since:.2f} s: "
                                          f"|q1 - pi| = {e1:.2f}, |q2| = {e2:.2f} rad")
            return
        if self.mode == BRAKE:
            braked = t - self._brake_since >= c.min_brake_s - 1e-9
            if self._at_rest(x):
                if self._settled_since is None:
                    self._settled_since = t
                if t - self._settled_since >= c.settle_time_s - 1e-9 and braked:
                    self._enter(t, SWING_UP, f"settled hanging at rest for {t - self._settled_since:.2f} s")
                    return
            else:
                self._settled_since = None
            if not self._hanging(x):
                self._hanging_since = None
                return
            if self._hanging_since is None:
                self._hanging_since = t
            if (c.settle_timeout_s > 0.0 and braked
                    and t - self._hanging_since >= c.settle_timeout_s - 1e-9):
                vmax = float(np.max(np.abs(x[2:])))
                self._enter(t, SWING_UP, f"hanging for {t - self._hanging_since:.2f} s without "
                                         f"coming to rest (|dq| = {vmax:.2f} rad/s): noise")

    def speed_capped(self, u: np.ndarray, x: np.ndarray) -> np.ndarray:
        """``u`` with the main joint's command cut to 0 where it would drive |dq_main| further
        beyond ``speed_cap_rad_s`` (it never adds energy there)."""
        cap, a = self.config.speed_cap_rad_s, self.robot.active
        if cap > 0.0 and abs(float(x[2 + a])) > cap and float(u[a]) * float(x[2 + a]) > 0.0:
            u = u.copy()
            u[a] = 0.0
        return u

    def brake_command(self, x: np.ndarray) -> np.ndarray:
        """Damping (or acrobot counter-pumping) on the main joint, saturated; passive exactly 0."""
        return brake_command(self.config, self.robot, x)

    # ------------------------------------------------------------------ the loop

    def feedback(self, t: float, x: np.ndarray) -> tuple[np.ndarray, Diagnostics]:
        """State in, command out: (u (2,) N m, diagnostics with this update's mode)."""
        x = np.asarray(x, dtype=float).reshape(-1)
        if x.shape != (4,) or not np.isfinite(x).all():
            self._last_mode_rti = False
            return np.zeros(2), Diagnostics(Status.NAN_STATE, self.mode or BRAKE, qp_iterations=0)
        n_tr = len(self.transitions)
        self._check(t, x)
        if self.mode == BRAKE:
            u = self.brake_command(x)
            d = Diagnostics(Status.OK, BRAKE, qp_iterations=0)
            self._last_mode_rti = False
        else:
            u, d = self.rti.feedback(t, x)
            u = np.array(u, dtype=float)
            u[self.robot.passive] = 0.0 if self.rti.config.mode == "compliant" else u[self.robot.passive]
            u = self.speed_capped(u, x)
            self._qp_fail_run = self._qp_fail_run + 1 if d.status != Status.OK else 0
            self._last_mode_rti = d.status != Status.NAN_STATE
            d.mode = self.mode
        if len(self.transitions) > n_tr:
            d.transitions = tuple(self.transitions[n_tr:])
        return u, d

    def prepare(self) -> None:
        """The RTI's preparation while it is in charge; nothing while braking."""
        if self._last_mode_rti:
            self.rti.prepare()

    def record(self) -> RunRecord:
        return RunRecord(swing_ups=self.swing_ups, transitions=list(self.transitions),
                         stall_hedged_updates=self.rti.record().stall_hedged_updates)


def load_recovery_config(robot: str, path: str | None = None, **overrides: Any) -> RecoveryConfig:
    """The ``recovery:`` section of ``dp_nmpc/config/{robot}.yaml`` (or ``path``), then overrides."""
    from .config import load_section

    return load_section(robot, "recovery", RecoveryConfig.from_dict, path, **overrides)


__all__ = ["BRAKE", "HOLD", "SWING_UP", "RecoveringController", "RecoveryConfig", "brake_command",
           "load_recovery_config", "reference_at"]
