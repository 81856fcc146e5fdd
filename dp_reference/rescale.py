"""A swing-up reference for another model: similarity scaling and re-planning (no rclpy).

A reference planned for one cell fails on a cell a few per cent different.  When only inertia
(M, C scaled by a) and gravity (G scaled by g) change, x(t) = x_ref(t / sigma) under
tau(t) = g tau_ref(t / sigma), sigma = sqrt(a / g), solves the new dynamics exactly
(``similarity_scales``, ``scaled_reference``).  With friction and delay it is only close, so
``replan_by_simulation`` lets the tracking controller follow the scaled reference on a simulated
plant of the new model (``SimPlant`` in lock-step) and takes the simulated closed-loop trajectory
as the new reference; ``replan`` instead seeds the swing-up OCP with it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from dp_model import BaseParams, wrap_angle

INERTIA_TERMS = ("P1", "P2", "P3", "P6")
GRAVITY_TERMS = ("P4", "P5")

#: Time factors tried in turn on the similarity time scale.
TIME_FACTORS = (1.0, 1.03, 0.97, 1.06, 0.94, 1.1, 0.9)


def similarity_scales(params: BaseParams, reference_params: BaseParams) -> tuple[float, float]:
    """(time scale sigma, torque scale g): geometric-mean inertia ratio a and gravity ratio g of
    ``params`` to ``reference_params``; sigma = sqrt(a / g)."""
    v, v0 = params.values(), reference_params.values()
    a = math.exp(float(np.mean([math.log(v[n] / v0[n]) for n in INERTIA_TERMS])))
    g = math.exp(float(np.mean([math.log(v[n] / v0[n]) for n in GRAVITY_TERMS])))
    return math.sqrt(a / g), g


def scaled_reference(X: np.ndarray, U: np.ndarray, swing_up_nodes: int, dt: float, sigma: float,
                     g: float) -> tuple[np.ndarray, np.ndarray]:
    """Swing-up part of (X (4, n), U (2, n-1)) time-scaled by sigma and torque-scaled by g, on the
    same node spacing; returns (X (4, m+1), U (2, m)) ending at the last swing-up node's state."""
    n = int(swing_up_nodes)
    m = max(int(round(n * sigma)), 1)
    t_new = np.arange(m + 1) * dt / sigma
    t_old = np.arange(n + 1) * dt
    Xs = np.vstack([np.interp(t_new, t_old, X[i, :n + 1]) for i in range(4)])
    Xs[2:] /= sigma
    Xs[:, -1] = X[:, n]
    tu_new = (np.arange(m) + 0.5) * dt / sigma
    tu_old = (np.arange(n) + 0.5) * dt
    Us = np.vstack([np.interp(tu_new, tu_old, U[i, :n]) for i in range(U.shape[0])]) * g
    return Xs, Us


def reference_at(X: np.ndarray, dt: float, tau: float) -> np.ndarray:
    """State (4,) of the reference X (4, n) on the ``dt`` grid at ``tau`` s, linearly
    interpolated between nodes; before the start the first node, after the end the last."""
    f = max(tau, 0.0) / dt
    n = X.shape[1]
    i = min(int(math.floor(f)), n - 1)
    if i >= n - 1:
        return X[:, -1].copy()
    return X[:, i] + (f - i) * (X[:, i + 1] - X[:, i])


@dataclass(frozen=True)
class Replan:
    """A new reference (X (4, n), U (2, n-1) with the hold) and how it was obtained."""

    X: np.ndarray
    U: np.ndarray
    converged: bool
    status: str
    sigma: float
    torque_scale: float
    duration_s: float
    solve_time_s: float


def replan(params: BaseParams, robot: str, mode: str, X: np.ndarray, U: np.ndarray,
           swing_up_nodes: int, dt: float, reference_params: BaseParams,
           ocp_max_iter: int = 200) -> Replan:
    """A swing-up reference (with hold) for ``params``: the OCP seeded by the scaled reference."""
    from .generate import append_hold
    from .ocp import OcpSolution, load_ocp_config, solve_swing_up

    t0 = time.perf_counter()
    sigma, g = similarity_scales(params, reference_params)
    Xs, Us = scaled_reference(X, U, swing_up_nodes, dt, sigma, g)
    m = Us.shape[1]
    cfg = load_ocp_config(print_level=0, warm_starts=(), max_iter=ocp_max_iter)
    hold_s = (X.shape[1] - 1 - swing_up_nodes) * dt
    if abs(cfg.dt_s - dt) > 1e-12:
        raise ValueError(f"reference dt {dt} s differs from the OCP's {cfg.dt_s} s")
    bound = float(cfg.torque_bounds(robot, mode).max())
    Us = np.clip(Us, -bound, bound)
    seed = OcpSolution(Xs, Us, "", True, 0, 0.0, 0.0, 0.0, 0.0)
    res = solve_swing_up(params, robot, mode, cfg, m * dt, log=lambda *_: None, print_level=0,
                         seed=seed)
    if res.converged and res.solution is not None:
        Xn, Un = res.solution.X, res.solution.U.copy()
        status = res.solution.status
    else:
        Xn, Un = Xs, Us
        status = (res.attempts[-1]["status"] if res.attempts else "not solved") + " (scaled reference used)"
    Xh, Uh = append_hold(Xn, Un, hold_s, dt)
    return Replan(X=Xh, U=Uh, converged=bool(res.converged), status=str(status), sigma=sigma,
                  torque_scale=g, duration_s=m * dt, solve_time_s=time.perf_counter() - t0)


@dataclass(frozen=True)
class Tracking:
    """One simulated tracking run: success, states x (k+1, 4), applied torques u (k, 2) per
    update, and the final distance to upright (rad)."""

    ok: bool
    x: np.ndarray
    u: np.ndarray
    error_rad: float


def simulate_tracking(make_controller: Callable[[np.ndarray, np.ndarray], Any], params: BaseParams,
                      robot: str, X: np.ndarray, U: np.ndarray, dt: float, period_s: float,
                      latency_steps: int, assist_nm: float = 0.0, settle_s: float = 1.0,
                      substeps: int = 4, pos_tol_rad: float = 0.8, vel_tol_rad_s: float = 12.0
                      ) -> Tracking:
    """``make_controller(X, U)`` tracking (X, U) on a noise-free ``SimPlant`` of ``params`` whose
    commands arrive ``latency_steps`` updates late.  Success: the recovery's tracking tolerances
    hold over the swing-up and the state is within 0.05 rad and 0.5 rad/s of upright ``settle_s``
    after the reference reaches the hold (the controller's ``hold_start`` node)."""
    from dp_hardware_bridge.lockstep import PerfectEstimator, run_lockstep
    from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig

    ctrl = make_controller(X, U)
    swing_s = ctrl.hold_start * dt
    steps = int(round((swing_s + settle_s) / period_s))
    plant = SimPlant(SimPlantConfig.ideal(robot=robot, period_s=period_s, substeps=substeps,
                                          command_latency_steps=int(latency_steps),
                                          passive_assist_nm=assist_nm,
                                          initial_state=[float(v) for v in X[:, 0]],
                                          velocity_limit_rad_s=math.inf, torque_limit_nm=math.inf),
                     params)

    def lost(t: float, x: np.ndarray) -> bool:
        if not np.isfinite(x).all() or np.abs(x[2:]).max() > 40.0:
            return True
        r = reference_at(X, dt, t)
        return t < swing_s and (np.abs(wrap_angle(x[:2] - r[:2])).max() > pos_tol_rad
                                or np.abs(x[2:] - r[2:]).max() > vel_tol_rad_s)

    # One more sample than updates: the state after the last update is judged too.
    log = run_lockstep(plant, ctrl, (steps + 1) * period_s, PerfectEstimator(), stop=lost)
    xe = log.x_true[-1]
    err = float(max(abs(wrap_angle(xe[0] - math.pi)), abs(wrap_angle(xe[1]))))
    complete = not log.stopped and len(log.t) == steps + 1
    ok = complete and err < 0.05 and float(np.abs(xe[2:]).max()) < 0.5
    # Applied torques: the command queue of the plant (zeros for the first latency_steps updates).
    u_applied = np.vstack([np.zeros((int(latency_steps), 2)), log.u])[:max(len(log.t) - 1, 0)]
    return Tracking(ok, log.x_true, u_applied, err)


def reference_from_simulation(xs: np.ndarray, us: np.ndarray, period: float, dt: float,
                              swing_up_nodes: int, hold_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Node states (every dt) and node-averaged applied torques of a simulated swing-up, plus the
    upright hold: a reference the simulated model follows exactly under its own feedback."""
    from .generate import append_hold

    r = int(round(dt / period))
    m = int(swing_up_nodes)
    Xn = xs[:m * r + 1:r].T.copy()
    Un = us[:m * r].reshape(m, r, 2).mean(axis=1).T.copy()
    return append_hold(Xn, Un, hold_s, dt)


def replan_by_simulation(params: BaseParams, robot: str, latency_steps: int, X: np.ndarray,
                         U: np.ndarray, swing_up_nodes: int, dt: float, reference_params: BaseParams,
                         make_controller: Callable[[np.ndarray, np.ndarray], Any], period_s: float,
                         torque_bound_nm: float, assist_nm: float = 0.0,
                         time_factors: tuple[float, ...] = TIME_FACTORS) -> Replan:
    """A reference for ``params`` without an OCP: the current reference scaled by the similarity
    transform (times ``time_factors`` in turn) is tracked by ``make_controller(X, U)`` on a
    simulated plant of ``params``; the first candidate that swings up and settles becomes the new
    reference (its simulated node states and torques), re-checked once by simulation."""
    from .generate import append_hold

    t0 = time.perf_counter()
    sigma0, g = similarity_scales(params, reference_params)
    hold_s = (X.shape[1] - 1 - swing_up_nodes) * dt

    def track(Xr: np.ndarray, Ur: np.ndarray) -> Tracking:
        return simulate_tracking(make_controller, params, robot, Xr, Ur, dt, period_s, latency_steps,
                                 assist_nm)

    status = "no candidate swung up in simulation"
    best: tuple[float, np.ndarray, np.ndarray, float] | None = None
    for k in time_factors:
        sigma = sigma0 * k
        Xs, Us = scaled_reference(X, U, swing_up_nodes, dt, sigma, g)
        Us = np.clip(Us, -torque_bound_nm, torque_bound_nm)
        Xh, Uh = append_hold(Xs, Us, hold_s, dt)
        tr = track(Xh, Uh)
        if best is None or tr.error_rad < best[0]:
            best = (tr.error_rad, Xh, Uh, sigma)
        if not tr.ok:
            continue
        Xn, Un = reference_from_simulation(tr.x, tr.u, period_s, dt, Us.shape[1], hold_s)
        tr2 = track(Xn, Un)
        if tr2.ok:
            return Replan(X=Xn, U=Un, converged=True, status=f"simulated swing-up (time factor {k:g}, "
                          f"final error {tr2.error_rad:.3f} rad)", sigma=sigma, torque_scale=g,
                          duration_s=Us.shape[1] * dt, solve_time_s=time.perf_counter() - t0)
        status = (f"time factor {k:g}: its simulated trajectory did not re-track "
                  f"(error {tr2.error_rad:.3f} rad)")
    assert best is not None
    _, Xh, Uh, sigma = best
    return Replan(X=Xh, U=Uh, converged=False, status=status + "; scaled reference used", sigma=sigma,
                  torque_scale=g, duration_s=(swing_up_nodes * sigma) * dt,
                  solve_time_s=time.perf_counter() - t0)


__all__ = ["GRAVITY_TERMS", "INERTIA_TERMS", "Replan", "TIME_FACTORS", "Tracking", "reference_at",
           "reference_from_simulation", "replan", "replan_by_simulation", "scaled_reference",
           "similarity_scales", "simulate_tracking"]
