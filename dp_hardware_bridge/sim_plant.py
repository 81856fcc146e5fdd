"""Simulated CloudPendulum cell: the dp_model dynamics plus the platform's realism (no rclpy).

One control period of the plant, from sample k (time t_k, true state x_k) to sample k+1:

1. The command given to ``step`` is queued; the torque applied over [t_k, t_k+1) is the command
   given ``command_latency_steps`` calls earlier (zero before that).  With the default 1, the
   command answering sample k acts from period k+1 on.
2. Robot mask: acrobot keeps the elbow component, pendubot the shoulder; the passive component
   is clipped to +-``passive_assist_nm`` (default 0: zeroed).  Torque pulses are added (they act
   through the motor and appear in the measured effort).  After a safety exception, or while an
   organiser reset holds the pendulum, the applied torque is zero.
3. ``substeps`` RK4 steps over the actual period (``period_s`` plus optional Gaussian jitter),
   one call of ``dp_model.multi_step_function(substeps)``.
4. Instantaneous disturbances (jump, push, reset) with time <= t_k+1 are applied, so sample
   k+1 already shows them.  Then sample k+1 is taken: hardware velocity = true velocity
   ``velocity_lag_s`` earlier (linear interpolation of the true velocities at the sample times,
   any lag >= 0; the first sample's before t_0) + white noise,
   effort = torque applied over the period just finished, positions quantised and wrapped.
5. Safety exceptions as the platform raises them: |hardware velocity| > ``velocity_limit_rad_s``
   or |measured effort| > ``torque_limit_nm`` ends the experiment: ``exception`` is set (reason,
   time, value) and the torque stays zero from then on (the pendulum keeps moving freely).

``measure()`` returns the sample published at t_k; with ``measurement_latency_steps`` = m its
stamp is t_k but its values are those taken at t_(k-m) (t_0 values for k < m).
Disturbances resolve to period boundaries: an event at time t acts at the first t_k >= t.

Disturbances (``disturbances``: a JSON list, see ``disturbances_json``):
``{"kind": "jump", "t": s, "state": [q1, q2, dq1, dq2]}``: true state set instantly;
``{"kind": "push", "t": s, "dq": [dq1, dq2]}``: velocity jump added;
``{"kind": "pulse", "t": s, "joint": 0|1, "duration_s": s, "torque_nm": N m}``: torque added
on a joint for the periods starting in [t, t + duration_s);
``{"kind": "reset", "t": s, "state": [4], "hold_s": s}``: organiser reset: positions forced to
the target and held at rest (zero velocity, controller torque ignored) for hold_s, then
released from ``state``.
"""

from __future__ import annotations

import json
import math
from collections import deque
from dataclasses import dataclass, field, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import yaml

import dp_model
from dp_model.robots import ASSIST_LIMIT_NM, get_robot

#: Shipped defaults (ROS params-file layout, node name ``sim_plant``).
CONFIG_PATH = Path(str(resources.files("dp_hardware_bridge") / "config" / "sim_plant.yaml"))
NODE_NAME = "sim_plant"

DISTURBANCE_KINDS: dict[str, tuple[str, ...]] = {
    "jump": ("t", "state"),
    "push": ("t", "dq"),
    "pulse": ("t", "joint", "duration_s", "torque_nm"),
    "reset": ("t", "state", "hold_s"),
}

#: Two times closer than this (s) count as equal when matching events to period boundaries.
_TIME_TOL_S = 1e-9


@dataclass(frozen=True)
class SimPlantConfig:
    """Configuration of ``SimPlant``; every field becomes a ROS parameter of the node.

    Units: SI (s, rad, rad/s, N m).  ``params_file`` "" means the shipped cell-203 model.
    """

    params_file: str = ""
    robot: str = "acrobot"
    passive_assist_nm: float = 0.0
    initial_state: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])
    period_s: float = 0.0025
    substeps: int = 5
    quantisation_rad: float = 2 * math.pi / 65536
    velocity_noise_rad_s: float = 0.05
    velocity_lag_s: float = 0.003      # hardware velocity lags the true one (any lag >= 0)
    measurement_latency_steps: int = 0
    command_latency_steps: int = 1
    jitter_s: float = 0.0
    seed: int = 0
    wrap_positions: bool = True
    velocity_limit_rad_s: float = 50.0
    torque_limit_nm: float = 0.15
    disturbances: str = "[]"

    def __post_init__(self) -> None:
        get_robot(self.robot)
        if not 0.0 <= self.passive_assist_nm <= ASSIST_LIMIT_NM:
            raise ValueError(f"passive_assist_nm = {self.passive_assist_nm} outside [0, {ASSIST_LIMIT_NM}] "
                             "(the spec's development-only assist)")
        if len(self.initial_state) != dp_model.NX:
            raise ValueError(f"initial_state needs 4 values [q1, q2, dq1, dq2], got {self.initial_state}")
        if not self.period_s > 0 or self.substeps < 1:
            raise ValueError(f"period_s must be > 0 and substeps >= 1, got {self.period_s}, {self.substeps}")
        for name in ("quantisation_rad", "velocity_noise_rad_s", "velocity_lag_s", "jitter_s",
                     "measurement_latency_steps", "command_latency_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        parse_disturbances(self.disturbances)

    @classmethod
    def from_yaml(cls, path: str | Path | None = None, **overrides: Any) -> SimPlantConfig:
        """Config from a params file (default: the shipped one), then ``overrides``."""
        values = {k: v for k, v in yaml_defaults(path).items() if k in _field_names(cls)}
        values.update(overrides)
        return cls(**values)

    @classmethod
    def ideal(cls, **overrides: Any) -> SimPlantConfig:
        """Realism off: no quantisation, noise, latency or jitter; positions not wrapped."""
        values: dict[str, Any] = dict(quantisation_rad=0.0, velocity_noise_rad_s=0.0,
                                      velocity_lag_s=0.0, measurement_latency_steps=0,
                                      command_latency_steps=0, jitter_s=0.0, wrap_positions=False)
        values.update(overrides)
        return cls(**values)


def _field_names(cls: type) -> set[str]:
    return {f.name for f in fields(cls)}


def yaml_defaults(path: str | Path | None = None, node_name: str = NODE_NAME) -> dict[str, Any]:
    """The ``<node_name>: ros__parameters:`` mapping of a params file (default: shipped file)."""
    path = Path(path) if path else CONFIG_PATH
    doc = yaml.safe_load(path.read_text()) or {}
    section = doc.get(node_name, doc.get("/**", {})) or {}
    params = section.get("ros__parameters", section)
    if not isinstance(params, dict):
        raise ValueError(f"{path}: '{node_name}.ros__parameters' is not a mapping")
    return dict(params)


# ---------------------------------------------------------------- disturbances


@dataclass(frozen=True)
class Disturbance:
    """One scheduled disturbance; ``values`` holds the kind-specific fields (see module doc)."""

    kind: str
    t: float
    values: dict[str, Any]

    def as_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "t": self.t, **self.values}


def _disturbance(d: dict[str, Any]) -> Disturbance:
    if not isinstance(d, dict) or d.get("kind") not in DISTURBANCE_KINDS:
        raise ValueError(f"disturbance {d!r}: 'kind' must be one of {sorted(DISTURBANCE_KINDS)}")
    need = DISTURBANCE_KINDS[d["kind"]]
    missing = [k for k in need if k not in d]
    extra = sorted(set(d) - set(need) - {"kind"})
    if missing or extra:
        raise ValueError(f"disturbance {d!r}: missing fields {missing}, unknown fields {extra}")
    vals: dict[str, Any] = {}
    for k in need[1:]:
        if k in ("state", "dq"):
            v = [float(a) for a in d[k]]
            if len(v) != (4 if k == "state" else 2):
                raise ValueError(f"disturbance {d!r}: '{k}' has {len(v)} values")
        elif k == "joint":
            v = int(d[k])
            if v not in (0, 1):
                raise ValueError(f"disturbance {d!r}: 'joint' must be 0 (shoulder) or 1 (elbow)")
        else:
            v = float(d[k])
        vals[k] = v
    return Disturbance(d["kind"], float(d["t"]), vals)


def parse_disturbances(text: str) -> list[Disturbance]:
    """JSON list of disturbance dicts -> validated ``Disturbance`` list, sorted by time."""
    try:
        raw = json.loads(text or "[]")
    except json.JSONDecodeError as e:
        raise ValueError(f"disturbances is not valid JSON: {e}") from None
    if not isinstance(raw, list):
        raise ValueError("disturbances must be a JSON list of dicts")
    return sorted((_disturbance(d) for d in raw), key=lambda d: d.t)


def disturbances_json(*items: dict[str, Any]) -> str:
    """Build the ``disturbances`` parameter from dicts, e.g. ``{"kind": "push", "t": 1, "dq": [0, 2]}``."""
    text = json.dumps([dict(d) for d in items])
    parse_disturbances(text)
    return text


# ---------------------------------------------------------------- plant


@dataclass(frozen=True, eq=False)
class Sample:
    """What /joint_states carries: t [s], q (2,) rad, dq (2,) rad/s hardware velocity, effort (2,) N m."""

    t: float
    q: np.ndarray
    dq: np.ndarray
    effort: np.ndarray


class SimPlant:
    """The double pendulum of ``params`` as a CloudPendulum cell sampled every ``period_s``.

    ``step(tau_cmd (2,) N m)`` advances one period; ``measure() -> Sample`` is the current
    sample; ``x`` (4,) is the true continuous state at ``t`` [s]; ``exception`` is None or the
    platform's reason; ``events`` lists the disturbances and exceptions that happened (dicts).
    Deterministic for a given ``seed``.
    """

    def __init__(self, config: SimPlantConfig | None = None, params: dp_model.BaseParams | None = None
                 ) -> None:
        self.config = config or SimPlantConfig()
        c = self.config
        if params is None:
            params = dp_model.load_params(c.params_file or dp_model.shipped_params_path())
        self.params = params
        self._robot = get_robot(c.robot)
        self._step_fn = dp_model.BufferedFunction(dp_model.multi_step_function(int(c.substeps)))
        self._step_fn.inputs[3][...] = params.to_vector()
        self._disturbances = parse_disturbances(c.disturbances)
        self.reset()

    # -------------------------------------------------------- state

    def reset(self, state: Any = None) -> None:
        """Back to t = 0 at ``state`` (4,) (default ``initial_state``); RNG re-seeded."""
        c = self.config
        self.x = np.array(c.initial_state if state is None else state, dtype=float).reshape(dp_model.NX)
        self.t = 0.0
        self.k = 0
        self._jitter_offset_s = 0.0
        self._true_dq: deque[tuple[float, np.ndarray]] = deque()   # (t, true dq) back to t - lag
        self.exception: str | None = None
        self.exception_info: dict[str, Any] | None = None
        self.events: list[dict[str, Any]] = []
        self.tau_applied = np.zeros(2)
        noise_seq, jitter_seq = np.random.SeedSequence(int(c.seed)).spawn(2)
        self._noise_rng = np.random.default_rng(noise_seq)
        self._jitter_rng = np.random.default_rng(jitter_seq)
        self._commands: deque[np.ndarray] = deque([np.zeros(2)] * c.command_latency_steps)
        self._pending = list(self._disturbances)
        self._pulses: list[Disturbance] = []
        self._hold_until: float | None = None
        self._hold_release: np.ndarray | None = None
        self._samples: deque[Sample] = deque(maxlen=c.measurement_latency_steps + 1)
        self._apply_instant_disturbances()
        self._take_sample(np.zeros(2))

    @property
    def holding(self) -> bool:
        """True while an organiser reset holds the pendulum."""
        return self._hold_until is not None

    def measure(self) -> Sample:
        """The sample of time ``t`` (values from ``measurement_latency_steps`` samples earlier)."""
        oldest = self._samples[0]
        return Sample(self.t, oldest.q.copy(), oldest.dq.copy(), oldest.effort.copy())

    # -------------------------------------------------------- one period

    def step(self, tau_cmd: Any) -> Sample:
        """Advance one control period with command ``tau_cmd`` (2,) N m; return the new sample."""
        c = self.config
        self._commands.append(np.array(tau_cmd, dtype=float).reshape(2))
        tau_ctrl = self._actuated(self._commands.popleft())
        h = c.period_s
        if c.jitter_s > 0:
            h = max(h + c.jitter_s * float(self._jitter_rng.standard_normal()), 0.1 * c.period_s)
        tau = tau_ctrl + self._pulse_torque()
        if self._hold_until is not None or self.exception is not None:
            tau = np.zeros(2)
        if self._hold_until is None:
            f = self._step_fn
            f.inputs[0][...] = self.x
            f.inputs[1][...] = tau
            f.inputs[2][...] = h / c.substeps
            f()
            self.x = f.outputs[0].copy()
        self.k += 1
        self._jitter_offset_s += h - c.period_s
        self.t = self.k * c.period_s + self._jitter_offset_s     # exactly k * period_s without jitter
        self.tau_applied = tau
        if self._hold_until is not None and self.t >= self._hold_until - _TIME_TOL_S:
            self.x = self._hold_release.copy()
            self._hold_until = self._hold_release = None
            self._event({"kind": "disturbance", "type": "reset_released", "state": self.x.tolist()})
        self._apply_instant_disturbances()
        self._take_sample(tau)
        return self.measure()

    def _actuated(self, tau_cmd: np.ndarray) -> np.ndarray:
        """Robot mask and passive-assist clip of a command (2,) N m."""
        tau = np.zeros(2)
        a, p = self._robot.active, self._robot.passive
        tau[a] = tau_cmd[a]
        lim = self.config.passive_assist_nm
        tau[p] = min(max(tau_cmd[p], -lim), lim) if lim > 0 else 0.0
        return tau

    def _due(self, pulses: bool) -> list[Disturbance]:
        """Remove and return the pending (pulse or instantaneous) disturbances due at ``t``."""
        due = [d for d in self._pending if (d.kind == "pulse") == pulses and d.t <= self.t + _TIME_TOL_S]
        self._pending = [d for d in self._pending if not any(d is e for e in due)]
        return due

    def _pulse_torque(self) -> np.ndarray:
        """Torque pulses acting over the period that starts at ``t``, (2,) N m."""
        for d in self._due(pulses=True):
            self._pulses.append(d)
            self._event({"kind": "disturbance", "type": d.kind, **d.values, "t": d.t, "t_applied": self.t})
        tau = np.zeros(2)
        self._pulses = [d for d in self._pulses if self.t < d.t + d.values["duration_s"] - _TIME_TOL_S]
        for d in self._pulses:
            tau[d.values["joint"]] += d.values["torque_nm"]
        return tau

    def _apply_instant_disturbances(self) -> None:
        """Jumps, pushes and resets due at ``t`` (pulses act from the period starting at ``t``)."""
        for d in self._due(pulses=False):
            v = d.values
            if d.kind == "jump":
                self.x = np.array(v["state"], dtype=float)
            elif d.kind == "push":
                self.x[2:4] += v["dq"]
            elif d.kind == "reset":
                target = np.array(v["state"], dtype=float)
                if v["hold_s"] > _TIME_TOL_S:
                    self.x = np.concatenate([target[:2], np.zeros(2)])
                    self._hold_until = self.t + v["hold_s"]
                    self._hold_release = target
                else:
                    self.x = target
            self._event({"kind": "disturbance", "type": d.kind, **v, "t": d.t, "t_applied": self.t})

    def _lagged_velocity(self) -> np.ndarray:
        """True velocity at ``t - velocity_lag_s`` (2,) rad/s, interpolated between sample times.

        A difference-based hardware velocity lags the true one (cell-202 recordings: about 3 ms).
        """
        lag = self.config.velocity_lag_s
        hist = self._true_dq
        hist.append((self.t, self.x[2:4].copy()))
        if lag <= 0:
            while len(hist) > 1:
                hist.popleft()
            return hist[0][1].copy()
        t_want = self.t - lag
        while len(hist) > 2 and hist[1][0] <= t_want + _TIME_TOL_S:
            hist.popleft()     # keep one sample at or before t - lag
        if len(hist) == 1 or t_want <= hist[0][0]:
            return hist[0][1].copy()
        # segment [t_a, t_b] containing t - lag (the newest one for lag <= one period)
        (t_a, dq_a), (t_b, dq_b) = hist[0], hist[1]
        if t_b - t_a <= _TIME_TOL_S:
            return dq_b.copy()
        w = min((t_b - self.t + lag) / (t_b - t_a), 1.0)
        return (1.0 - w) * dq_b + w * dq_a

    def _take_sample(self, effort: np.ndarray) -> None:
        """Sample of the true state at ``t``; check the platform's safety limits."""
        c = self.config
        dq = self._lagged_velocity()
        if c.velocity_noise_rad_s > 0:
            dq += c.velocity_noise_rad_s * self._noise_rng.standard_normal(2)
        q = self.x[0:2].copy()
        if c.wrap_positions:
            q = np.asarray(dp_model.wrap_angle(q), dtype=float)
        if c.quantisation_rad > 0:
            q = np.round(q / c.quantisation_rad) * c.quantisation_rad
            if c.wrap_positions:
                q[q >= math.pi] -= 2 * math.pi
        self._samples.append(Sample(self.t, q, dq, np.array(effort, dtype=float)))
        if self.exception is None:
            j = int(np.argmax(np.abs(dq)))
            if abs(dq[j]) > c.velocity_limit_rad_s:
                self._raise("velocity", j, float(dq[j]), c.velocity_limit_rad_s, "rad/s")
            j = int(np.argmax(np.abs(effort)))
            if self.exception is None and abs(effort[j]) > c.torque_limit_nm:
                self._raise("torque", j, float(effort[j]), c.torque_limit_nm, "N m")

    def _raise(self, reason: str, joint: int, value: float, limit: float, unit: str) -> None:
        self.exception = (f"{reason} limit: |{'dq' if reason == 'velocity' else 'tau'}{joint + 1}| = "
                          f"{abs(value):.4g} {unit} > {limit:g} {unit} at t = {self.t:.4f} s")
        self.exception_info = {"kind": "exception", "type": reason, "reason": reason, "joint": joint,
                               "value": value, "limit": limit, "t": self.t, "message": self.exception}
        self._event(dict(self.exception_info))

    def _event(self, ev: dict[str, Any]) -> None:
        ev.setdefault("t", self.t)
        ev["k"] = self.k
        self.events.append(ev)

    def with_config(self, **changes: Any) -> SimPlant:
        """A fresh plant with some config fields changed (same model parameters)."""
        return SimPlant(replace(self.config, **changes), self.params)


__all__ = [
    "CONFIG_PATH", "DISTURBANCE_KINDS", "Disturbance", "Sample", "SimPlant", "SimPlantConfig",
    "disturbances_json", "parse_disturbances", "yaml_defaults",
]
