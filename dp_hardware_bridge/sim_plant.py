"""Simulated CloudPendulum cell: the dp_model dynamics plus the platform's realism (no rclpy).

One control period of the plant, from sample k (time t_k, true state x_k) to sample k+1:

1. The command given to ``step`` is queued; the torque applied over [t_k, t_k+1) is the command
   given ``command_latency_steps`` calls earlier (zero before that).  With the default 1, the
   command answering sample k acts from period k+1 on.
2. Robot mask: acrobot keeps the elbow component, pendubot the shoulder; the passive component
   is clipped to +-``passive_assist_nm`` (default 0: zeroed).  With ``torque_time_constant_s``
   T > 0 the motor follows the command as a first-order lag, exact over the period: the lag
   state y jumps to u + (y - u) exp(-h/T) and the torque applied over the period is the exact
   response's mean, u + (y - u) (T/h) (1 - exp(-h/T)) (the impulse is exact).  White torque
   noise is added on the active joint: one Gaussian draw per period of SD ``torque_noise_nm``
   x sqrt(``period_s`` / h), i.e. a constant spectral density, so a stalled step of h carries
   the impulse white noise would, not one draw held for the whole stall (decision 0030).  Then
   torque pulses are added (all act through the motor and appear in the measured effort).
   After a safety exception, or while an organiser reset holds the pendulum, the applied torque
   is zero.
3. ``substeps`` RK4 steps over the actual period h, one call of
   ``dp_model.multi_step_function(substeps)``: h = ``period_s``, plus (``jitter_replay``) the
   replayed step sequence's deviation from its nominal period times ``jitter_replay_scale``,
   plus optional Gaussian jitter (``jitter_s``); at least 0.1 ``period_s``.
4. Instantaneous disturbances (jump, push, reset) with time <= t_k+1 are applied, so sample
   k+1 already shows them.  Then sample k+1 is taken: hardware velocity = true velocity
   ``velocity_lag_s`` earlier (linear interpolation of the true velocities at the sample times,
   any lag >= 0; the first sample's before t_0) + white noise,
   effort = torque applied over the period just finished, positions quantised and wrapped.
   With ``reading_age_max_s`` A > 0 a reading is not taken at its stamp: positions and hardware
   velocity show the true state a ~ U(0, A) earlier (one draw per sample, capped at the last
   step; positions by cubic Hermite over it), as a cell that answers with its last internal
   cycle's state does; the stamp stays t_k.
5. Safety exceptions as the platform raises them: |hardware velocity| > ``velocity_limit_rad_s``
   or |measured effort| > ``torque_limit_nm`` ends the experiment: ``exception`` is set (reason,
   time, value) and the torque stays zero from then on (the pendulum keeps moving freely).

``measure()`` returns the sample published at t_k; with ``measurement_latency_steps`` = m its
stamp is t_k but its values are those taken at t_(k-m) (t_0 values for k < m): a delay of
whole samples (m periods without jitter).

``jitter_replay``: "" (off), "cell202" (the shipped step sequence of a real control run, see
``dp_hardware_bridge/data/README.md``) or a ``.npy``/``.txt`` file of steps in s; replay starts
at step ``jitter_replay_start`` and cycles.
Disturbances resolve to period boundaries: an event at time t acts at the first t_k >= t.

Disturbances (``disturbances``: a JSON list, see ``disturbances_json``): the kinds of
``dp_hardware_bridge.disturbances`` (jump, reset, push, pulse, and any registered there); a
kind's phase says whether it changes the state at a sample (4. above) or adds torque (2.).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import yaml

import dp_model
from dp_model.robots import (
    ASSIST_LIMIT_NM,
    CONTROL_PERIOD_S,
    PLATFORM_TORQUE_LIMIT_NM,
    PLATFORM_VELOCITY_LIMIT_RAD_S,
    ROBOTS,
    get_robot,
)
from dp_model.settings import check_settings, from_mapping, pick, setting

from . import disturbances as dist
from .disturbances import TIME_TOL_S as _TIME_TOL_S
from .disturbances import Disturbance

#: Shipped defaults (ROS params-file layout, node name ``sim_plant``).
CONFIG_PATH = Path(str(resources.files("dp_hardware_bridge") / "config" / "sim_plant.yaml"))
NODE_NAME = "sim_plant"

#: kind name -> ``Disturbance`` class (the live registry of ``dp_hardware_bridge.disturbances``).
DISTURBANCE_KINDS = dist.REGISTRY


@dataclass(frozen=True)
class SimPlantConfig:
    """Configuration of ``SimPlant``; every field becomes a (read-only) ROS parameter of the node.

    Units: SI (s, rad, rad/s, N m).  ``params_file`` "" means the shipped cell-203 model.
    """

    params_file: str = setting("", "plant model file (\"\" = dp_model/params/cell203.yaml)")
    robot: str = setting("acrobot", "acrobot (elbow driven) or pendubot (shoulder driven)",
                         choices=tuple(ROBOTS))
    passive_assist_nm: float = setting(0.0, "development-only passive-joint assist", unit="N m",
                                       min=0.0, max=ASSIST_LIMIT_NM)
    initial_state: list[float] = setting([0.0, 0.0, 0.0, 0.0], "initial state q1, q2, dq1, dq2",
                                         unit="rad, rad/s", length=dp_model.NX)
    period_s: float = setting(CONTROL_PERIOD_S, "control period", unit="s", min=0.0,
                              min_exclusive=True)
    substeps: int = setting(5, "RK4 substeps per period", min=1)
    quantisation_rad: float = setting(2 * math.pi / 65536, "encoder quantisation (2 pi / 65536); "
                                      "0 = off", unit="rad", min=0.0)
    velocity_noise_rad_s: float = setting(0.05, "SD of white noise on the hardware velocity",
                                          unit="rad/s", min=0.0)
    elbow_noise_factor: float = setting(1.0, "the elbow's velocity noise is this times "
                                        "velocity_noise_rad_s (cell 202's recordings: about 6, "
                                        "docs/decisions/0023-measured-velocity-noise.md)", min=0.0)
    velocity_lag_s: float = setting(0.003, "lag of the hardware velocity behind the true one "
                                    "(any lag, interpolated)", unit="s", min=0.0)
    reading_age_max_s: float = setting(0.0, "each sample's positions and hardware velocity show the "
                                       "state a ~ U(0, this) before its stamp (the cell's last "
                                       "internal cycle; capped at the last step); 0 = off",
                                       unit="s", min=0.0)
    measurement_latency_steps: int = setting(0, "samples carry values this many periods old",
                                             unit="periods", min=0)
    command_latency_steps: int = setting(1, "the command answering sample k acts from period "
                                         "k + this", unit="periods", min=0)
    jitter_s: float = setting(0.0, "SD of the actual period", unit="s", min=0.0)
    torque_noise_nm: float = setting(0.0, "SD of white torque noise on the active joint per "
                                     "period_s (one draw a period, SD scaled by sqrt(period_s / h) "
                                     "on a step of h)", unit="N m", min=0.0)
    torque_time_constant_s: float = setting(0.0, "first-order lag of the motor torque; "
                                            "0 = instantaneous", unit="s", min=0.0)
    jitter_replay: str = setting("", "replayed sample steps: \"\" off, \"cell202\" (shipped real "
                                 "control run) or a .npy/.txt file of steps in s")
    jitter_replay_scale: float = setting(1.0, "factor on the replayed steps' deviation from 2.5 ms",
                                         min=0.0)
    jitter_replay_start: int = setting(0, "first replayed step (the sequence cycles)", min=0)
    seed: int = setting(0, "random seed of noise and jitter")
    wrap_positions: bool = setting(True, "positions reported in [-pi, pi) as the hardware does")
    velocity_limit_rad_s: float = setting(PLATFORM_VELOCITY_LIMIT_RAD_S, "platform safety "
                                          "exception above this |hardware velocity|",
                                          unit="rad/s", min=0.0, min_exclusive=True)
    torque_limit_nm: float = setting(PLATFORM_TORQUE_LIMIT_NM, "platform safety exception above "
                                     "this |measured torque|", unit="N m", min=0.0,
                                     min_exclusive=True)
    disturbances: str = setting("[]", "JSON list of disturbances (see dp_hardware_bridge.sim_plant)")

    def __post_init__(self) -> None:
        check_settings(self)
        parse_disturbances(self.disturbances)
        if self.jitter_replay:
            load_step_sequence(self.jitter_replay)

    @classmethod
    def from_yaml(cls, path: str | Path | None = None, **overrides: Any) -> SimPlantConfig:
        """Config from a params file (default: the shipped one), then ``overrides``."""
        return from_mapping(cls, pick(cls, yaml_defaults(path)), str(path or CONFIG_PATH), **overrides)

    @classmethod
    def ideal(cls, **overrides: Any) -> SimPlantConfig:
        """Realism off: no quantisation, noise, latency or jitter; positions not wrapped."""
        values: dict[str, Any] = dict(quantisation_rad=0.0, velocity_noise_rad_s=0.0,
                                      velocity_lag_s=0.0, measurement_latency_steps=0,
                                      command_latency_steps=0, jitter_s=0.0, wrap_positions=False)
        values.update(overrides)
        return cls(**values)


def yaml_defaults(path: str | Path | None = None, node_name: str = NODE_NAME) -> dict[str, Any]:
    """The ``<node_name>: ros__parameters:`` mapping of a params file (default: shipped file)."""
    path = Path(path) if path else CONFIG_PATH
    doc = yaml.safe_load(path.read_text()) or {}
    section = doc.get(node_name, doc.get("/**", {})) or {}
    params = section.get("ros__parameters", section)
    if not isinstance(params, dict):
        raise ValueError(f"{path}: '{node_name}.ros__parameters' is not a mapping")
    return dict(params)


#: The shipped step sequences (``jitter_replay`` names): file, array key, unit (s per count).
STEP_SEQUENCES: dict[str, tuple[str, str, float]] = {
    "cell202": ("cell202_sample_steps.npz", "steps_100ns", 1e-7),
}
#: Nominal period of the recorded step sequences (the CloudPendulum's 400 Hz), s.
STEP_SEQUENCE_NOMINAL_S = 0.0025


def load_step_sequence(name_or_path: str) -> np.ndarray:
    """Sample steps (n,) s of a shipped sequence name or a ``.npy``/``.txt`` file (one step a line)."""
    if name_or_path in STEP_SEQUENCES:
        fname, key, unit = STEP_SEQUENCES[name_or_path]
        with resources.as_file(resources.files("dp_hardware_bridge") / "data" / fname) as f:
            return np.load(f)[key].astype(float) * unit
    path = Path(name_or_path)
    if not path.is_file():
        raise ValueError(f"jitter_replay {name_or_path!r}: neither a shipped sequence "
                         f"({sorted(STEP_SEQUENCES)}) nor a file")
    steps = np.load(path) if path.suffix == ".npy" else np.loadtxt(path, ndmin=1)
    steps = np.asarray(steps, dtype=float).reshape(-1)
    if steps.size == 0 or not np.all(np.isfinite(steps)) or np.any(steps <= 0):
        raise ValueError(f"{path}: jitter_replay needs a non-empty list of positive steps in s")
    return steps


# ---------------------------------------------------------------- disturbances


def parse_disturbances(text: str) -> list[Disturbance]:
    """JSON list of disturbance dicts -> validated ``Disturbance`` list, sorted by time."""
    return dist.parse_json(text)


def disturbances_json(*items: dict[str, Any] | Disturbance) -> str:
    """Build the ``disturbances`` parameter from dicts or disturbances, e.g.
    ``{"kind": "push", "t": 1, "dq": [0, 2]}``."""
    return dist.to_json(items)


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
        self._step_fn.input("p")[...] = params.to_vector()
        self._replay = load_step_sequence(c.jitter_replay) if c.jitter_replay else None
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
        # New streams are appended: the first children do not depend on how many are spawned.
        noise_seq, jitter_seq, torque_seq, age_seq = np.random.SeedSequence(int(c.seed)).spawn(4)
        self._noise_rng = np.random.default_rng(noise_seq)
        self._jitter_rng = np.random.default_rng(jitter_seq)
        self._torque_rng = np.random.default_rng(torque_seq)
        self._age_rng = np.random.default_rng(age_seq)
        self._prev_x: tuple[float, np.ndarray] | None = None   # (t, true x) of the previous sample
        self._tau_lag = np.zeros(2)     # first-order torque lag state, N m
        self._commands: deque[np.ndarray] = deque([np.zeros(2)] * c.command_latency_steps)
        self._pending = list(self._disturbances)
        self._torque_disturbances: list[Disturbance] = []      # phase "torque", active
        self._hold_until: float | None = None
        self._hold_release: np.ndarray | None = None
        self._hold_kind = ""
        self._samples: deque[Sample] = deque(maxlen=c.measurement_latency_steps + 1)
        self._apply_instant_disturbances()
        self._take_sample(np.zeros(2))

    @property
    def holding(self) -> bool:
        """True while an organiser reset holds the pendulum."""
        return self._hold_until is not None

    def hold(self, until_s: float, release_state: Any, kind: str) -> None:
        """Hold the pendulum (state frozen, torque zero) until ``until_s`` [s], then set
        ``release_state`` (4,) and log ``<kind>_released`` (disturbances call this)."""
        self._hold_until = float(until_s)
        self._hold_release = np.array(release_state, dtype=float).reshape(dp_model.NX)
        self._hold_kind = kind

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
        h = self._period()
        tau = self._motor(tau_ctrl, h) + self._pulse_torque()
        if self._hold_until is not None or self.exception is not None:
            tau = np.zeros(2)
        if self._hold_until is None:
            f = self._step_fn
            f.input("x")[...] = self.x
            f.input("tau")[...] = tau
            f.input("h")[...] = h / c.substeps
            f()
            self.x = f.output("x_next").copy()
        self.k += 1
        self._jitter_offset_s += h - c.period_s
        self.t = self.k * c.period_s + self._jitter_offset_s     # exactly k * period_s without jitter
        self.tau_applied = tau
        if self._hold_until is not None and self.t >= self._hold_until - _TIME_TOL_S:
            self.x = self._hold_release.copy()
            self._prev_x = None          # no reading interpolates across the release
            self._hold_until = self._hold_release = None
            self._event({"kind": "disturbance", "type": f"{self._hold_kind}_released",
                         "state": self.x.tolist()})
        self._apply_instant_disturbances()
        self._take_sample(tau)
        return self.measure()

    def _period(self) -> float:
        """The actual length of the period starting at sample k, s."""
        c = self.config
        h = c.period_s
        if self._replay is not None:
            step = self._replay[(c.jitter_replay_start + self.k) % len(self._replay)]
            h = h + c.jitter_replay_scale * (step - STEP_SEQUENCE_NOMINAL_S)
        if c.jitter_s > 0:
            h = h + c.jitter_s * float(self._jitter_rng.standard_normal())
        return max(h, 0.1 * c.period_s)

    def _motor(self, tau: np.ndarray, h: float) -> np.ndarray:
        """Torque the motor applies over a period of h s for the actuated command ``tau`` (2,) N m."""
        c = self.config
        if c.torque_time_constant_s > 0:
            a = math.exp(-h / c.torque_time_constant_s)
            mean = tau + (self._tau_lag - tau) * (c.torque_time_constant_s / h) * (1.0 - a)
            self._tau_lag = tau + (self._tau_lag - tau) * a
            tau = mean
        if c.torque_noise_nm > 0:
            tau = tau.copy()
            # constant spectral density: the impulse's variance grows with h, not with h**2
            tau[self._robot.active] += (c.torque_noise_nm * math.sqrt(c.period_s / h)
                                        * float(self._torque_rng.standard_normal()))
        return tau

    def _actuated(self, tau_cmd: np.ndarray) -> np.ndarray:
        """Robot mask and passive-assist clip of a command (2,) N m."""
        tau = np.zeros(2)
        a, p = self._robot.active, self._robot.passive
        tau[a] = tau_cmd[a]
        lim = self.config.passive_assist_nm
        tau[p] = min(max(tau_cmd[p], -lim), lim) if lim > 0 else 0.0
        return tau

    def _due(self, phase: str) -> list[Disturbance]:
        """Remove and return the pending disturbances of ``phase`` due at ``t``."""
        due = [d for d in self._pending if d.phase == phase and d.t <= self.t + _TIME_TOL_S]
        self._pending = [d for d in self._pending if not any(d is e for e in due)]
        return due

    def _disturbance_event(self, d: Disturbance) -> None:
        self._event({"kind": "disturbance", "type": d.kind, **d.values, "t": d.t, "t_applied": self.t})

    def _pulse_torque(self) -> np.ndarray:
        """Torque disturbances (pulses) acting over the period that starts at ``t``, (2,) N m."""
        for d in self._due("torque"):
            self._torque_disturbances.append(d)
            self._disturbance_event(d)
        tau = np.zeros(2)
        self._torque_disturbances = [d for d in self._torque_disturbances if self.t < d.end_s - _TIME_TOL_S]
        for d in self._torque_disturbances:
            tau += d.torque_at(self.t)
        return tau

    def _apply_instant_disturbances(self) -> None:
        """State disturbances (jumps, pushes, resets) due at ``t``; torque ones act from the period
        starting at ``t``."""
        for d in self._due("state"):
            d.apply(self)
            self._disturbance_event(d)
            self._prev_x = None          # no reading interpolates across the jump

    def _lagged_velocity(self, age_s: float = 0.0) -> np.ndarray:
        """True velocity at ``t - velocity_lag_s - age_s`` (2,) rad/s, interpolated between sample
        times.

        A difference-based hardware velocity lags the true one (cell-202 recordings: about 3 ms).
        """
        c = self.config
        lag = c.velocity_lag_s + age_s
        hist = self._true_dq
        hist.append((self.t, self.x[2:4].copy()))
        if c.velocity_lag_s + c.reading_age_max_s <= 0:
            while len(hist) > 1:
                hist.popleft()
            return hist[0][1].copy()
        t_keep = self.t - c.velocity_lag_s - c.reading_age_max_s
        while len(hist) > 2 and hist[1][0] <= t_keep + _TIME_TOL_S:
            hist.popleft()     # keep one sample at or before the oldest time a reading may want
        t_want = self.t - lag
        if len(hist) == 1 or t_want < hist[0][0]:
            return hist[0][1].copy()
        i = 0                  # segment [t_a, t_b] containing t - lag
        while i + 2 < len(hist) and hist[i + 1][0] <= t_want + _TIME_TOL_S:
            i += 1
        (t_a, dq_a), (t_b, dq_b) = hist[i], hist[i + 1]
        if t_b - t_a <= _TIME_TOL_S:
            return dq_b.copy()
        w = min((t_b - self.t + lag) / (t_b - t_a), 1.0)
        return (1.0 - w) * dq_b + w * dq_a

    def _aged_positions(self, age_s: float) -> np.ndarray:
        """True positions at ``t - age_s`` (2,) rad, ``age_s`` within the last step: cubic Hermite
        on it."""
        if age_s <= 0.0 or self._prev_x is None:
            return self.x[0:2].copy()
        t_a, x_a = self._prev_x
        h = self.t - t_a
        if h <= _TIME_TOL_S:
            return self.x[0:2].copy()
        s = 1.0 - age_s / h                  # fraction of the step from t_a (_take_sample caps age)
        h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
        h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
        return h00 * x_a[0:2] + h10 * h * x_a[2:4] + h01 * self.x[0:2] + h11 * h * self.x[2:4]

    def _take_sample(self, effort: np.ndarray) -> None:
        """Sample of the true state at ``t``; check the platform's safety limits."""
        c = self.config
        age = 0.0
        if c.reading_age_max_s > 0 and self._prev_x is not None:
            age = min(c.reading_age_max_s * float(self._age_rng.random()), self.t - self._prev_x[0])
        dq = self._lagged_velocity(age)
        if c.velocity_noise_rad_s > 0:
            dq += (c.velocity_noise_rad_s * np.array([1.0, c.elbow_noise_factor])
                   * self._noise_rng.standard_normal(2))
        q = self._aged_positions(age)
        self._prev_x = (self.t, self.x.copy())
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
    "CONFIG_PATH", "DISTURBANCE_KINDS", "STEP_SEQUENCES", "STEP_SEQUENCE_NOMINAL_S", "Disturbance",
    "Sample", "SimPlant", "SimPlantConfig", "disturbances_json", "load_step_sequence",
    "parse_disturbances", "yaml_defaults",
]
