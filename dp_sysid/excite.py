"""Excitation design of the spec and its run on the simulated plant (no rclpy).

Pure signal design: free-swing release states; a two-phase multisine whose phases are chosen
D-optimally (maximum log det of the Fisher information of the 12 parameters, from rollout
sensitivities) under |tau| <= torque_limit and a velocity bound; burst chirps with a velocity
guard. ``run_excitation`` drives ``dp_hardware_bridge.sim_plant.SimPlant`` (elbow-driven
acrobot) and returns the measured Trajectory, truncated at a platform exception (aborted).
``run_excitation_bridge`` runs the same excitation (``Excitation``: one torque law for both)
through the CloudPendulum bridge's session loop (``dp_hardware_bridge.cloudpendulum.BridgeLoop``,
with its booking, pure-torque mode, local clip, velocity abort, torque-live warm-up and
zero torque + stop_experiment on every exit path) as the loop's per-sample command source.
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from dp_model import NP, BaseParams, rollout

from .trajectory import SysidError, Trajectory

DEFAULT_DURATION_S = {"free-swing": 6.0, "multisine": 4.0, "chirp": 3.0}


@dataclass(frozen=True)
class ExciteConfig:
    """kind: free-swing | multisine | chirp; torque on the elbow (acrobot), SI units."""

    kind: str = "multisine"
    duration_s: float | None = None
    torque_limit_nm: float = 0.06
    velocity_limit_rad_s: float = 20.0   # multisine design bound / chirp guard
    q1_0: float = 1.0                    # free swing release angle, rad
    period_s: float = 0.005
    seed: int = 0
    candidates: int = 12                 # multisine: random phase sets compared by log det F
    f_lo_hz: tuple[float, float] = (0.5, 2.0)   # phase A / phase B lowest frequency
    f_hi_hz: tuple[float, float] = (3.0, 8.0)   # phase A / phase B highest frequency
    n_sines: int = 6
    chirp_bursts: int = 3
    velocity_noise_rad_s: float = 0.05
    jitter_s: float = 0.0005

    def duration(self) -> float:
        return float(self.duration_s or DEFAULT_DURATION_S[self.kind])


def free_swing_initial_state(q1_0: float) -> np.ndarray:
    """Release state [q1_0, 0, 0, 0]; the spec's free swings use q1(0) in [0.6, 2.4] rad."""
    if not 0.0 < q1_0 < math.pi:
        raise SysidError(f"free swing: q1(0) = {q1_0} rad outside (0, pi)")
    return np.array([q1_0, 0.0, 0.0, 0.0])


def multisine(t: np.ndarray, freqs_hz: np.ndarray, phases: np.ndarray, amplitude: float) -> np.ndarray:
    """Sum of sines scaled so that max |u| = amplitude (N m)."""
    u = np.sin(2 * np.pi * np.outer(t, freqs_hz) + phases).sum(axis=1)
    peak = np.abs(u).max()
    return amplitude * u / peak if peak > 0 else u


def two_phase_multisine(t: np.ndarray, cfg: ExciteConfig, phases_a: np.ndarray,
                        phases_b: np.ndarray, amplitude: float | None = None) -> np.ndarray:
    """Phase A (first half, low band) then phase B (second half, high band), N m."""
    half = t[-1] / 2 if t.size else 0.0
    u = np.zeros_like(t)
    for ph, (lo, hi), sel in ((phases_a, (cfg.f_lo_hz[0], cfg.f_hi_hz[0]), t < half),
                              (phases_b, (cfg.f_lo_hz[1], cfg.f_hi_hz[1]), t >= half)):
        f = np.linspace(lo, hi, cfg.n_sines)
        amp = cfg.torque_limit_nm if amplitude is None else amplitude
        u[sel] = multisine(t[sel] - (0 if ph is phases_a else half), f, ph, amp)
    return u


def fisher_information(params: BaseParams, taus: np.ndarray, dt: float,
                       x0: np.ndarray | None = None, rel_step: float = 1e-4) -> tuple[np.ndarray, np.ndarray]:
    """(Fisher information (12, 12) of relative parameters from angle sensitivities, rollout (n+1, 4)).

    Finite-difference sensitivities of the rollout angles (rad) to p_i (1 + rel_step).
    """
    x0 = np.zeros(4) if x0 is None else x0
    p = params.to_vector()
    base = rollout(x0, taus, dt, params)
    s = np.empty((base.shape[0] * 2, NP))
    for i in range(NP):
        dp = p.copy()
        step = rel_step * max(abs(p[i]), 1e-7)
        dp[i] += step
        s[:, i] = ((rollout(x0, taus, dt, dp)[:, :2] - base[:, :2]) / step * max(abs(p[i]), 1e-7)).ravel()
    return s.T @ s, base


def design_multisine(params: BaseParams, cfg: ExciteConfig) -> tuple[np.ndarray, dict[str, Any]]:
    """D-optimal two-phase multisine torque (n,) N m on the control grid, and its design record.

    Random phase sets are compared by log det of the Fisher information; sets whose nominal
    rollout exceeds the velocity bound are rejected. When all are rejected the amplitude is
    lowered (x 0.7, up to 8 times) below the torque limit.
    """
    n = int(round(cfg.duration() / cfg.period_s))
    t = np.arange(n) * cfg.period_s
    rng = np.random.default_rng(cfg.seed)
    best: tuple[float, np.ndarray] | None = None
    tried = rejected = 0
    amp = cfg.torque_limit_nm
    for _ in range(8 * cfg.candidates):
        if best is None and tried and tried % cfg.candidates == 0:
            amp *= 0.7
        elif best is not None and tried >= cfg.candidates:
            break
        pa, pb = rng.uniform(0, 2 * np.pi, cfg.n_sines), rng.uniform(0, 2 * np.pi, cfg.n_sines)
        u = two_phase_multisine(t, cfg, pa, pb, amp)
        taus = np.stack([np.zeros(n), u], axis=1)
        fim, xs = fisher_information(params, taus, cfg.period_s)
        tried += 1
        if np.abs(xs[:, 2:]).max() > cfg.velocity_limit_rad_s:
            rejected += 1
            continue
        sign, logdet = np.linalg.slogdet(fim)
        score = logdet if sign > 0 else -np.inf
        if best is None or score > best[0]:
            best = (score, u)
    if best is None:
        raise SysidError(f"multisine: all {tried} candidates exceed the velocity bound "
                         f"{cfg.velocity_limit_rad_s} rad/s; lower torque_limit_nm")
    return best[1], {"log_det_fisher": float(best[0]), "candidates": tried, "rejected": rejected,
                     "amplitude_nm": amp}


def burst_chirp(t: float, cfg: ExciteConfig) -> float:
    """Burst chirps: each burst a linear chirp 1 -> 6 Hz over 60 % of the burst, then rest, N m."""
    burst = cfg.duration() / cfg.chirp_bursts
    tb = t % burst
    on = 0.6 * burst
    if tb >= on:
        return 0.0
    f0, f1 = 1.0, 6.0
    phase = 2 * np.pi * (f0 * tb + 0.5 * (f1 - f0) / on * tb**2)
    return float(cfg.torque_limit_nm * np.sin(phase))


class VelocityGuard:
    """Trips when any |dq| exceeds ``limit`` and releases below ``release`` x limit (rad/s).

    While tripped the chirp is replaced by an elbow brake tau = -clip(k dq2, +-brake_nm) with
    k = brake_nm / (0.5 limit), which takes energy out of the swing (zero torque alone lets a
    chirp-pumped swing run on to the platform limit). ``brake_nm = 0``: zero torque.
    """

    def __init__(self, limit: float, release: float = 0.7, brake_nm: float = 0.0) -> None:
        self.limit, self.release, self.tripped, self.trips = limit, release, False, 0
        self.brake_nm = brake_nm

    def __call__(self, dq: np.ndarray, tau: float) -> float:
        v = float(np.abs(dq).max())
        if not self.tripped and v > self.limit:
            self.tripped, self.trips = True, self.trips + 1
        elif self.tripped and v < self.release * self.limit:
            self.tripped = False
        if not self.tripped:
            return tau
        k = self.brake_nm / (0.5 * self.limit)
        return float(-np.clip(k * dq[1], -self.brake_nm, self.brake_nm))


class Excitation:
    """The torque law of one excitation, shared by the sim plant and the bridge.

    ``torque(k, t, dq)`` -> elbow torque (N m) for excitation sample k (0 <= k < n) at
    excitation time t (s) with measured velocity dq (2,): the D-optimal multisine's sample k,
    the guarded burst chirp at t, or 0 (free swing). The multisine is designed on construction
    (seconds of CPU: before any booking).
    """

    LABELS = {"free-swing": "free_q1={q1:g}", "multisine": "oid_multisine", "chirp": "oid_chirp"}

    def __init__(self, cfg: ExciteConfig, params: BaseParams) -> None:
        if cfg.kind not in self.LABELS:
            raise SysidError(f"excite: unknown kind {cfg.kind!r}")
        self.cfg = cfg
        self.n = int(round(cfg.duration() / cfg.period_s))
        self.design: dict[str, Any] = {}
        self.u_plan = np.zeros(self.n)
        if cfg.kind == "multisine":
            self.u_plan, self.design = design_multisine(params, cfg)
        self.guard = VelocityGuard(cfg.velocity_limit_rad_s, brake_nm=cfg.torque_limit_nm)

    @property
    def label(self) -> str:
        return self.LABELS[self.cfg.kind].format(q1=self.cfg.q1_0)

    @property
    def group(self) -> str:
        return "free" if self.cfg.kind == "free-swing" else "exc"

    def torque(self, k: int, t: float, dq: np.ndarray) -> float:
        if self.cfg.kind == "chirp":
            return self.guard(dq, burst_chirp(t, self.cfg))
        return float(self.u_plan[k]) if 0 <= k < self.n else 0.0


def run_excitation(cfg: ExciteConfig, params: BaseParams, plant_params: BaseParams | None = None,
                   **plant_overrides: Any) -> Trajectory:
    """Run the excitation on SimPlant (true model ``plant_params``, design model ``params``).

    The plant applies each command in the period it is given (command latency 0), so /command
    at sample k is the torque of step k. A platform exception ends the run: the samples up to it
    are kept and the trajectory is marked aborted.
    """
    from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig

    exc = Excitation(cfg, params)
    n = exc.n
    x0 = free_swing_initial_state(cfg.q1_0) if cfg.kind == "free-swing" else np.zeros(4)
    pc = SimPlantConfig(**{"robot": "acrobot", "initial_state": x0.tolist(), "period_s": cfg.period_s,
                           "command_latency_steps": 0, "seed": cfg.seed, "jitter_s": cfg.jitter_s,
                           "velocity_noise_rad_s": cfg.velocity_noise_rad_s, **plant_overrides})
    plant = SimPlant(pc, plant_params or params)
    t, q, dq, tau = [], [], [], []
    abort_t = None
    for k in range(n + 1):
        s = plant.measure()
        u = exc.torque(k, s.t, s.dq) if (cfg.kind == "chirp" or k < n) else 0.0
        t.append(s.t)
        q.append(s.q)
        dq.append(s.dq)
        tau.append([0.0, u])
        if plant.exception is not None:
            abort_t = s.t
            break
        if k < n:
            plant.step([0.0, u])
    meta = {"key": cfg.kind, "label": exc.label, "group": exc.group,
            "aborted": abort_t is not None, "source": "sim_plant", "target": "sim", "design": exc.design,
            "guard_trips": exc.guard.trips}
    if abort_t is not None:
        meta["abort_t"] = abort_t
        meta["abort_reason"] = plant.exception
    return Trajectory(np.array(t), np.array(q), np.array(dq), np.array(tau), meta)


# ---------------------------------------------------------------- through the CloudPendulum bridge

#: Booking time beyond warm-up + excitation (s): the loop stops itself when the excitation ends.
BOOKING_SLACK_S = 1.0


def bridge_config_for(cfg: ExciteConfig, **overrides: Any) -> Any:
    """The ``BridgeConfig`` of an excitation run: elbow-driven ``Acrobot``, control period =
    excitation period, no wait for an answer (the command source answers at once), a booking
    long enough for warm-up + excitation; free swing: ``initial_state`` [q1_0, 0] for the
    organisers' preparation. ``overrides``: any ``BridgeConfig`` field."""
    from dp_hardware_bridge.cloudpendulum import BridgeConfig

    fields = {"experiment_type": "Acrobot", "control_period_s": cfg.period_s, "answer_wait_periods": 0.0,
              "record": True, "initial_state": ([float(free_swing_initial_state(cfg.q1_0)[0]), 0.0]
                                                if cfg.kind == "free-swing" else [0.0, 0.0])}
    fields.update({k: v for k, v in overrides.items() if v is not None})
    if "experiment_time_s" not in fields:
        live = int(fields.get("live_after_answers", 20)) * float(fields["control_period_s"])
        warm = 0.0 if cfg.kind == "free-swing" else live
        fields["experiment_time_s"] = round(warm + cfg.duration() + BOOKING_SLACK_S, 3)
    return BridgeConfig(**fields)


@dataclass
class BridgeExcitation:
    """A bridge run: ``traj`` (torque = what was sent to the cell), ``effort`` (N, 2) N m the
    measured torque per sample, ``status`` the loop's final status (masked), ``complete``."""

    traj: Trajectory
    effort: np.ndarray
    status: dict[str, Any]
    complete: bool


def run_excitation_bridge(cfg: ExciteConfig, params: BaseParams, bridge: Any, client: Any, token: Any,
                          log: Callable[[str, str], None] | None = None,
                          poll_s: float = 0.05) -> BridgeExcitation:
    """Run the excitation on a CloudPendulum cell through ``BridgeLoop`` (no ROS).

    ``bridge``: ``BridgeConfig`` (see ``bridge_config_for``); ``client``: an organisers'
    ``Client`` (or ``FakeClient``); ``token``: ``Secret``. The excitation is the loop's command
    source: every sample is answered at once. Torque goes live after the bridge's warm-up
    (zero torque); the excitation clock starts at the first live sample (free swing: at the
    first sample, the release after the booking's preparation to ``initial_state``), and when
    its n samples are done the loop is asked to stop (zero torque, stop_experiment).

    Every sample the loop read is recorded: stamp (wall, ns), q, dq, measured torque, and the
    torque actually sent for it (zero during the warm-up, clipped by the bridge); a sample whose
    send failed is kept with zero torque (the stop sent zero). The trajectory is marked
    ``aborted`` (``abort_t`` = its last sample, ``abort_reason`` masked) whenever the excitation
    did not run to its end: velocity abort, server error, stall, end of booking, Ctrl-C. A
    Ctrl-C in the calling thread stops the loop (``shutdown``) and still returns the recording.
    """
    from dp_hardware_bridge.cloudpendulum import BridgeLoop, CloudPendulumSession, mask

    exc = Excitation(cfg, params)     # designed before booking: no request may wait seconds
    n, period = exc.n, cfg.period_s
    session = CloudPendulumSession(client, token, bridge, log=log)
    rows: list[tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
    state: dict[str, Any] = {"pending": None, "t0": None, "done": False, "dropped": 0}
    zero = np.zeros(2)
    loop: BridgeLoop

    def on_sample(r: Any) -> None:
        state["pending"] = r

    def source(r: Any, deadline: float) -> tuple[np.ndarray, int]:
        if state["t0"] is None and (cfg.kind == "free-swing" or loop.live):
            state["t0"] = r.stamp_ns
        if state["t0"] is None or state["done"]:
            return zero, r.stamp_ns
        t = (r.stamp_ns - state["t0"]) * 1e-9
        k = int(round(t / period))
        if k >= n:
            state["done"] = True
            loop.request_stop("requested")
            return zero, r.stamp_ns
        return np.array([0.0, exc.torque(k, t, r.dq)]), r.stamp_ns

    def record(r: Any, sent: np.ndarray) -> None:
        if rows and r.stamp_ns <= rows[-1][0]:     # a wall clock stepped back: not a sample
            state["dropped"] += 1
            return
        rows.append((int(r.stamp_ns), r.q.copy(), r.dq.copy(), r.tau.copy(), sent))

    def on_tick(tick: dict[str, float]) -> None:
        r, state["pending"] = state["pending"], None
        if r is not None:
            record(r, np.array([tick["tau1_sent_nm"], tick["tau2_sent_nm"]]))

    loop = BridgeLoop(session, source, on_sample=on_sample, on_tick=on_tick)
    th = threading.Thread(target=loop.run, name="dp-sysid-excite-bridge", daemon=True)
    th.start()
    try:
        while not loop.finished.wait(poll_s):
            loop.check_stall()                     # a request that hangs: stop from here
    except KeyboardInterrupt:
        loop.request_stop("shutdown")
        if loop.phase == "running":    # a hung request must not delay the stop; while booking,
            session.stop("shutdown")   # the loop itself stops the session once it exists
        loop.finished.wait(5.0)
    th.join(5.0)
    if state["pending"] is not None:               # read, but its send failed: the stop sent zero
        record(state["pending"], zero.copy())
    status = loop.status()
    complete = bool(state["done"]) and not loop.fault
    if not rows:
        raise SysidError(mask(f"excite via CloudPendulum cell {bridge.cell_id}: no sample recorded "
                              f"({loop.reason}: {loop.detail})", token))
    ns = np.array([r[0] for r in rows], dtype=np.int64)
    t = (ns - ns[0]) * 1e-9
    meta: dict[str, Any] = {
        "key": cfg.kind, "label": exc.label, "group": exc.group, "aborted": not complete,
        "source": "cloudpendulum", "target": "cloudpendulum", "design": exc.design,
        "guard_trips": exc.guard.trips, "period_s": period, "n_design": n, "t0_ns": int(ns[0]),
        "excite_t0_ns": None if state["t0"] is None else int(state["t0"] - ns[0]),
        "torque_latency_note": "tau[k] is the torque sent right after sample k was read (no "
                               "answer wait): it acts on the cell from then until after sample k+1",
        "bridge": {"reason": loop.reason, "detail": loop.detail, "cell_id": bridge.cell_id,
                   "experiment_type": bridge.experiment_type, "experiment_time_s": bridge.experiment_time_s,
                   "initial_state_requested": list(bridge.initial_state),
                   "initial_state_measured": rows[0][1].tolist(),
                   "control_period_s": bridge.control_period_s, "torque_limit_nm": bridge.torque_limit_nm,
                   "velocity_abort_rad_s": bridge.velocity_abort_rad_s, "video_url": status["video_url"],
                   "live_iteration": loop.live_iteration, "counters": status["counters"],
                   "max_call_s": status["max_call_s"], "dropped_samples": state["dropped"]},
    }
    if not complete:
        meta["abort_t"] = float(t[-1])
        reason = f"{loop.reason}: {loop.detail}" if loop.detail else loop.reason
        meta["abort_reason"] = reason or "incomplete"
    meta = json.loads(mask(json.dumps(meta), token))   # nothing from a server reaches the bag unmasked
    traj = Trajectory(t, np.array([r[1] for r in rows]), np.array([r[2] for r in rows]),
                      np.array([r[4] for r in rows]), meta)
    return BridgeExcitation(traj, np.array([r[3] for r in rows]), json.loads(mask(json.dumps(status), token)),
                            complete)
