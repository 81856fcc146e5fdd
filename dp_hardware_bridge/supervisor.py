"""Safety supervisor logic: the last gate before the hardware (pure, no ROS).

Every failure ends in zero torque. A command from the NMPC is forwarded only while every rule
holds; rules are checked in this order on each command:

1. tripped (latched by a velocity above ``trip_velocity_rad_s`` until ``reset()``) -> zero;
2. no state yet, a NaN state, or a state older than ``max_age_periods`` control periods -> zero;
3. a command whose stamp (= the stamp of the /state it answers) is older than that, or NaN -> zero;
4. passive-joint torque: exactly 0 unless ``allow_passive_assist`` (then clipped to
   ``assist_limit_nm``); main-joint torque clipped to ``torque_limit_nm`` (never above the
   platform's ``PLATFORM_TORQUE_LIMIT_NM``); each counted;
5. a velocity above ``soft_velocity_rad_s`` -> brake (torque opposing the active joint's
   velocity, at most ``brake_max_nm``) or zero if ``brake`` is off.

``watchdog(now)`` is called at the control rate: if no command arrived for
``watchdog_periods`` control periods (or the supervisor is tripped), it returns zero torque.
Times are seconds in one time base (message stamps and the node clock).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from dp_model.robots import (
    ASSIST_LIMIT_NM,
    CONTROL_PERIOD_S,
    MAIN_TORQUE_LIMIT_NM,
    PLATFORM_TORQUE_LIMIT_NM,
    PLATFORM_VELOCITY_LIMIT_RAD_S,
    ROBOTS,
    get_robot,
)
from dp_model.settings import check_settings, setting, setting_of

OK, LIMITED, TRIPPED = "ok", "limited", "tripped"


@dataclass(frozen=True)
class SupervisorConfig:
    """Safety rules (SI units). ``robot`` selects the passive joint (dp_model.ROBOTS).

    The limits and the brake are changeable at run time (``SafetySupervisor.set_config``); the
    robot, the period, the passive-joint assist and the status rate are fixed at start.
    """

    robot: str = setting("acrobot", "acrobot (shoulder passive) or pendubot (elbow passive)",
                         choices=tuple(ROBOTS))
    control_period_s: float = setting(CONTROL_PERIOD_S, "control period (watchdog timer, "
                                      "freshness unit)", unit="s", min=0.0, min_exclusive=True)
    max_age_periods: float = setting(3.0, "state and command freshness", unit="periods",
                                     min=0.0, min_exclusive=True, read_only=False)
    watchdog_periods: float = setting(2.0, "NMPC silent this long -> zero torque", unit="periods",
                                      min=0.0, min_exclusive=True, read_only=False)
    torque_limit_nm: float = setting(MAIN_TORQUE_LIMIT_NM, "main-joint torque clip (capped at "
                                     f"the platform's {PLATFORM_TORQUE_LIMIT_NM} N m)", unit="N m",
                                     min=0.0, read_only=False)
    allow_passive_assist: bool = setting(False, "development only: passive-joint torque up to "
                                         "assist_limit_nm instead of exactly 0")
    assist_limit_nm: float = setting(ASSIST_LIMIT_NM, "passive-joint clip when assist is allowed",
                                     unit="N m", min=0.0, max=ASSIST_LIMIT_NM)
    soft_velocity_rad_s: float = setting(40.0, "above this |dq|: brake (or zero torque)",
                                         unit="rad/s", min=0.0, min_exclusive=True, read_only=False)
    trip_velocity_rad_s: float = setting(45.0, "above this |dq|: trip, zero torque until ~/reset "
                                         f"(platform limit {PLATFORM_VELOCITY_LIMIT_RAD_S:g})",
                                         unit="rad/s", min=0.0, min_exclusive=True, read_only=False)
    brake: bool = setting(True, "above the soft limit: brake (true) or zero torque (false)",
                          read_only=False)
    brake_gain_nm_s_rad: float = setting(0.002, "brake torque per active-joint velocity",
                                         unit="N m s/rad", min=0.0, read_only=False)
    brake_max_nm: float = setting(0.05, "brake torque bound", unit="N m", min=0.0, read_only=False)
    status_rate_hz: float = setting(10.0, "/safety/status heartbeat (steady clock)", unit="Hz",
                                    min=0.0, min_exclusive=True)

    def __post_init__(self) -> None:
        check_settings(self)
        if not self.soft_velocity_rad_s <= self.trip_velocity_rad_s:
            raise ValueError("SupervisorConfig: need 0 < soft_velocity_rad_s <= trip_velocity_rad_s")

    @property
    def max_age_s(self) -> float:
        return self.max_age_periods * self.control_period_s

    @property
    def watchdog_s(self) -> float:
        return self.watchdog_periods * self.control_period_s

    @property
    def main_limit_nm(self) -> float:
        return min(abs(self.torque_limit_nm), PLATFORM_TORQUE_LIMIT_NM)


COUNTERS = ("states", "commands", "forwarded", "zeroed", "clipped", "passive_zeroed", "passive_clipped",
            "nan_command", "nan_state", "stale_state", "stale_command", "no_state", "braked",
            "watchdog", "trips", "resets")


@dataclass
class _Memory:
    state_t: float | None = None          # stamp of the last good state
    state_nan: bool = False
    dq: np.ndarray = field(default_factory=lambda: np.zeros(2))
    last_rx: float | None = None          # node time of the last command
    start: float | None = None            # node time of the first state (watchdog origin)


class SafetySupervisor:
    """Decides the torque that reaches /command. See the module docstring for the rules.

    Parameters
    ----------
    config : SupervisorConfig, optional
    """

    def __init__(self, config: SupervisorConfig | None = None) -> None:
        self.config = config or SupervisorConfig()
        r = get_robot(self.config.robot)
        self.active, self.passive = r.active, r.passive
        self.counters = dict.fromkeys(COUNTERS, 0)
        self.tripped = False
        self.trip_reason = ""
        self.state = OK
        self.reason = ""
        self.last_tau = np.zeros(2)
        self.max_abs_velocity = 0.0
        self._m = _Memory()

    def set_config(self, config: SupervisorConfig) -> None:
        """Apply new limits from the next call on; only run-time fields may differ (ValueError
        naming the others). Counters, trip latch and memory are kept."""
        fixed = [f.name for f in fields(config) if setting_of(f).read_only
                 and getattr(config, f.name) != getattr(self.config, f.name)]
        if fixed:
            raise ValueError(f"SupervisorConfig: {fixed} cannot change while the supervisor runs")
        self.config = config

    # ---------------------------------------------------------------- inputs

    def on_state(self, t: float, q: Any, dq: Any, now: float | None = None) -> bool:
        """Record a /state (t stamp s, q (2,) rad, dq (2,) rad/s). True if it just tripped."""
        m = self._m
        self.counters["states"] += 1
        if m.start is None:
            m.start = t if now is None else now
        q_a = np.asarray(q if q is not None else [math.nan] * 2, dtype=float).reshape(2)
        dq_a = np.array(dq if dq is not None else [math.nan] * 2, dtype=float).reshape(2)
        # float checks: numpy reductions on 2-vectors cost microseconds each in the loop
        v0, v1 = float(dq_a[0]), float(dq_a[1])
        if not (math.isfinite(t) and math.isfinite(q_a[0]) and math.isfinite(q_a[1])
                and math.isfinite(v0) and math.isfinite(v1)):
            m.state_nan = True
            self.counters["nan_state"] += 1
            return False
        m.state_nan = False
        m.state_t = t
        m.dq = dq_a
        vmax = max(abs(v0), abs(v1))
        self.max_abs_velocity = max(self.max_abs_velocity, vmax)
        if vmax > self.config.trip_velocity_rad_s and not self.tripped:
            self.tripped = True
            self.trip_reason = f"velocity {vmax:.1f} rad/s > trip limit {self.config.trip_velocity_rad_s}"
            self.counters["trips"] += 1
            self._set(TRIPPED, "velocity_trip")
            self.last_tau = np.zeros(2)
            return True
        return False

    def on_command(self, t_stamp: float, tau: Any, now: float) -> np.ndarray:
        """The torque (2,) N m to send for an NMPC command stamped ``t_stamp`` arriving at ``now``."""
        cfg, m, c = self.config, self._m, self.counters
        c["commands"] += 1
        m.last_rx = now
        tau_a = np.asarray(tau if tau is not None else [math.nan] * 2, dtype=float).reshape(2)
        zero = np.zeros(2)
        if self.tripped:
            return self._zero(TRIPPED, "velocity_trip")
        if m.state_t is None:
            return self._zero(LIMITED, "no_state")
        if m.state_nan:
            return self._zero(LIMITED, "nan_state")
        if now - m.state_t > cfg.max_age_s:
            return self._zero(LIMITED, "stale_state")
        if not math.isfinite(t_stamp) or now - t_stamp > cfg.max_age_s or m.state_t - t_stamp > cfg.max_age_s:
            return self._zero(LIMITED, "stale_command")
        if not (math.isfinite(tau_a[0]) and math.isfinite(tau_a[1])):
            return self._zero(LIMITED, "nan_command")
        out = tau_a.copy()
        reasons: list[str] = []
        p, a = self.passive, self.active
        if out[p] != 0.0:
            if not cfg.allow_passive_assist:
                out[p] = 0.0
                reasons.append("passive_zeroed")
            elif abs(out[p]) > cfg.assist_limit_nm:
                out[p] = math.copysign(cfg.assist_limit_nm, out[p])
                reasons.append("passive_clipped")
        lim = cfg.main_limit_nm
        if abs(out[a]) > lim:
            out[a] = math.copysign(lim, out[a])
            reasons.append("clipped")
        if max(abs(float(m.dq[0])), abs(float(m.dq[1]))) > cfg.soft_velocity_rad_s:
            out = zero.copy()
            if cfg.brake:
                bmax = min(cfg.brake_max_nm, lim)
                out[a] = -float(np.clip(cfg.brake_gain_nm_s_rad * m.dq[a], -bmax, bmax))
            reasons.append("braked")
        for r in reasons:
            c[r] += 1
        c["forwarded"] += 1
        self.last_tau = out
        self._set(LIMITED if reasons else OK, ",".join(reasons))
        return out.copy()

    def watchdog(self, now: float) -> np.ndarray | None:
        """Zero torque (2,) if the NMPC fell silent (or tripped), else None."""
        m = self._m
        if self.tripped:
            self.last_tau = np.zeros(2)
            return np.zeros(2)
        origin = m.last_rx if m.last_rx is not None else m.start
        if origin is None or now - origin < self.config.watchdog_s - 1e-9:
            return None
        self.counters["watchdog"] += 1
        self.last_tau = np.zeros(2)
        self._set(LIMITED, "nmpc_silent")
        return np.zeros(2)

    def reset(self) -> tuple[bool, str]:
        """Clear a trip (the Trigger service). Refused while the velocity is still above the trip limit."""
        vmax = float(np.max(np.abs(self._m.dq)))
        if vmax > self.config.trip_velocity_rad_s:
            return False, f"velocity {vmax:.1f} rad/s still above the trip limit"
        was = self.tripped
        self.tripped = False
        self.trip_reason = ""
        self.counters["resets"] += 1
        self._set(OK, "reset")
        return True, "trip cleared" if was else "not tripped"

    # ---------------------------------------------------------------- status

    def status(self) -> dict[str, Any]:
        """JSON-ready status: state ok/limited/tripped, reason, counters and the last torque."""
        cfg = self.config
        return {"state": self.state, "reason": self.reason, "trip_reason": self.trip_reason,
                "counters": dict(self.counters), "last_tau_nm": self.last_tau.tolist(),
                "max_abs_velocity_rad_s": self.max_abs_velocity, "robot": cfg.robot,
                "allow_passive_assist": cfg.allow_passive_assist, "torque_limit_nm": cfg.main_limit_nm}

    def _set(self, state: str, reason: str) -> None:
        self.state, self.reason = state, reason

    def _zero(self, state: str, reason: str) -> np.ndarray:
        if reason in self.counters:
            self.counters[reason] += 1
        self.counters["zeroed"] += 1
        self.last_tau = np.zeros(2)
        self._set(state, reason)
        return np.zeros(2)
