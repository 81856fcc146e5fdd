"""Excitation design of the spec and its run on the simulated plant (no rclpy).

Pure signal design: free-swing release states; a two-phase multisine whose phases are chosen
D-optimally (maximum log det of the Fisher information of the 12 parameters, from rollout
sensitivities) under |tau| <= torque_limit and a velocity bound; burst chirps with a velocity
guard. ``run_excitation`` drives ``dp_hardware_bridge.sim_plant.SimPlant`` (elbow-driven
acrobot) and returns the measured Trajectory, truncated at a platform exception (aborted).
"""

from __future__ import annotations

import math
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


def run_excitation(cfg: ExciteConfig, params: BaseParams, plant_params: BaseParams | None = None,
                   **plant_overrides: Any) -> Trajectory:
    """Run the excitation on SimPlant (true model ``plant_params``, design model ``params``).

    The plant applies each command in the period it is given (command latency 0), so /command
    at sample k is the torque of step k. A platform exception ends the run: the samples up to it
    are kept and the trajectory is marked aborted.
    """
    from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig

    n = int(round(cfg.duration() / cfg.period_s))
    x0 = free_swing_initial_state(cfg.q1_0) if cfg.kind == "free-swing" else np.zeros(4)
    design: dict[str, Any] = {}
    u_plan = np.zeros(n)
    if cfg.kind == "multisine":
        u_plan, design = design_multisine(params, cfg)
    elif cfg.kind not in ("free-swing", "chirp"):
        raise SysidError(f"excite: unknown kind {cfg.kind!r}")
    pc = SimPlantConfig(**{"robot": "acrobot", "initial_state": x0.tolist(), "period_s": cfg.period_s,
                           "command_latency_steps": 0, "seed": cfg.seed, "jitter_s": cfg.jitter_s,
                           "velocity_noise_rad_s": cfg.velocity_noise_rad_s, **plant_overrides})
    plant = SimPlant(pc, plant_params or params)
    guard = VelocityGuard(cfg.velocity_limit_rad_s, brake_nm=cfg.torque_limit_nm)
    t, q, dq, tau = [], [], [], []
    abort_t = None
    for k in range(n + 1):
        s = plant.measure()
        if cfg.kind == "chirp":
            u = guard(s.dq, burst_chirp(s.t, cfg))
        else:
            u = float(u_plan[k]) if k < n else 0.0
        t.append(s.t)
        q.append(s.q)
        dq.append(s.dq)
        tau.append([0.0, u])
        if plant.exception is not None:
            abort_t = s.t
            break
        if k < n:
            plant.step([0.0, u])
    label = {"free-swing": f"free_q1={cfg.q1_0:g}", "multisine": "oid_multisine",
             "chirp": "oid_chirp"}[cfg.kind]
    meta = {"key": cfg.kind, "label": label, "group": "free" if cfg.kind == "free-swing" else "exc",
            "aborted": abort_t is not None, "source": "sim_plant", "design": design,
            "guard_trips": guard.trips}
    if abort_t is not None:
        meta["abort_t"] = abort_t
        meta["abort_reason"] = plant.exception
    return Trajectory(np.array(t), np.array(q), np.array(dq), np.array(tau), meta)
