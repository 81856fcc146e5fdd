"""Online identification and re-planning around the recovering NMPC (no rclpy).

The swing-up reference and the NMPC model are computed for one cell (the shipped cell-203
parameters).  On another cell a few per cent of inertia, gravity or friction difference makes
the 3-s compliant swing-up fail every time (``benchmarks/swingup_robustness.py``).  This module
lets the controller commission the cell it runs on from its own closed-loop data:

1. ``AdaptiveController`` logs every update's state estimate and command.
2. After a swing-up was lost and enough moving data is logged, it identifies the 12 base
   parameters (``identify``): the spec's re-anchored RK4 simulation-error fit (``dp_sysid``)
   over windows cut from the log, starting from the controller's model, with every window's
   initial state estimated too (``free_anchors``: the logged velocity estimates are noisy) and
   RK4 substeps short enough for the stiff friction at rest (``fit_max_substep_s``).  The command delay of
   the cell is unknown, so the fit is repeated with the commands delayed by each of
   ``latency_steps`` updates and the lowest cost wins; windows hit by something the model
   cannot explain (a push, an organizer reset) are dropped as outliers and the fit repeated.
3. If the identified model explains the data clearly better than the current one and an
   inertia or gravity term moved by ``min_param_change``, a new reference is planned for it
   (``replan_by_simulation``): the current reference, time-scaled by sqrt(inertia ratio /
   gravity ratio) and torque-scaled by the gravity ratio (the exact similarity transform when
   only those two change), is tracked by the NMPC on a simulated plant of the identified model
   with the identified delay; the first time factor whose simulation swings up and settles
   gives the new reference (the simulated node states and torques).  ``replan: ocp`` instead
   seeds the spec's swing-up OCP (``dp_reference``) with the scaled reference (slow: 24-192 s,
   and it often does not converge; the scaled reference is then used).
4. At the next update in ``BRAKE`` after the result is ready, the NMPC is rebuilt with the
   identified model and the new reference (delay compensation and bounds adapted, see
   ``adopted_nmpc_overrides``), and the next swing-up uses them.  The estimator should predict
   with the same model: the node graph passes it on ``/controller/model``; the lock-step
   ``dp_bringup.closed_loop`` calls ``VelocityEstimator.set_params``.
5. One identification gives one ``Candidate`` per ``gravity_factors`` entry (the identified
   model with P4, P5 times the factor, and its own reference): a fit from a few seconds of data
   is 1-4 % off, and the acrobot's swing-up fails on 1.5 %.  Every swing-up is credited to the
   candidate in use; after ``switch_after_failures`` lost swing-ups in a row the best other
   candidate by its Laplace success estimate takes over, and while nothing has worked the
   controller identifies again from the longer log.  The first candidate (factor 1) is planned
   and adopted first; the others (``plan_alternatives``, 2-3 s of CPU each) are planned while
   it is tried and join the list when done (no switch while they are pending).

Timing: with ``executor: process`` the work runs in a child process and is adopted when it is
done.  In lock-step simulation (``executor: inline``) it runs inside the update (the plant
waits) and its result is adopted only once the simulated time has advanced by the CPU time
the work took (``time.process_time``): the delay a background process on a free core would
have.  Not the wall time: that also counts the other benchmark jobs on the same cores and the
time a virtual machine's host takes away (20-40 % on a busy day here), which would make the
simulated cell's result depend on the machine's load.

Every identification is recorded in ``adaptations`` (times, delay, costs, parameters,
re-planning status, whether it was adopted).
"""

from __future__ import annotations

import dataclasses
import math
import time
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from dp_model import BaseParams

from .config import check_fields
from .recovery import BRAKE, HOLD, SWING_UP, RecoveringController, _wrap, reference_at
from .rti import RtiController

_INERTIA = ("P1", "P2", "P3", "P6")
_GRAVITY = ("P4", "P5")


@dataclass(frozen=True)
class AdaptationConfig:
    """When and how the controller identifies its cell and re-plans (SI units: s, rad/s)."""

    enabled: bool = False
    executor: str = "inline"          # inline (lock-step simulation) or process (real time)
    min_data_s: float = 4.0           # logged moving data needed before identifying
    max_data_s: float = 30.0          # the most recent data used
    window_s: float = 0.4             # re-anchored window length (the spec's 80 steps at 5 ms)
    moving_rad_s: float = 0.5         # a window counts only if some |dq| exceeds this
    latency_steps: tuple[int, ...] = (1, 2, 3)   # command delays tried, in updates
    outlier_factor: float = 6.0       # windows with MSE above this x the median are dropped
    min_improvement: float = 0.5      # adopt only if cost(identified) < this x cost(current) ...
    min_param_change: float = 0.03    # ... and an inertia or gravity term moved by this much: the
                                      # fit absorbs sensor lag and delay into 1-2 % changes even
                                      # on the cell the model came from (measured on cell 203)
    max_adaptations: int = 4          # identifications adopted per run
    max_identifications: int = 8      # identifications per run (adopted or not)
    # Candidates per adopted identification: the identified model with its gravity terms (P4, P5)
    # times each factor, each with its own re-planned reference.  The acrobot's swing-up fails on
    # a 1.5 % gravity error, about what 9 s of closed-loop data identifies (measured on the
    # cell-201 benchmark logs); which way the error goes is not known, so the controller tries.
    gravity_factors: tuple[float, ...] = (1.0, 1.03, 0.97)
    switch_after_failures: int = 2    # lost swing-ups in a row before another candidate is tried
    min_gap_s: float = 10.0           # simulated/real time between two identifications
    # IPOPT iterations of each fit, without the trf fallback: the fits converge in 11-15
    # iterations; a wrong delay can make IPOPT wander and fail (a cell-201 pendubot log: 47
    # iterations, then 200 trf evaluations, 58 s of CPU), and that delay loses on cost anyway.
    fit_max_iter: int = 30
    max_windows: int = 24             # windows per fit, spread evenly over the log (9.6 s of data)
    # The log's states are the estimator's: velocities 0.05-0.1 rad/s noisy and filtered with the
    # controller's (wrong) model.  Windows starting at those states drift, and the parameters
    # absorb it: 1-3 % inertia/gravity errors (acrobot), up to 7 % (pendubot) from 4 s of data.
    # Free anchors estimate each window's initial state too (dp_sysid.objective.Objective).
    free_anchors: bool = True
    free_anchor_delays: int = 2       # delays (the best by the anchored fit) refitted with them:
                                      # the same result as all 3 on 4 benchmark logs, 15-40 % less CPU
    # RK4 substep of the fit: the plant's smoothed Coulomb term (eps 0.05 rad/s) is stiff at
    # rest, 1074 1/s on cell 203, 2387 1/s with the cell-204 friction (dp_model.friction_stiffness);
    # one 2.5-ms RK4 step per update is unstable above 1114 1/s and the fit then models an
    # integrator artefact.  0.84 ms = 3 substeps per update, stable up to 3300 1/s.
    fit_max_substep_s: float = 0.00084
    max_torque_nm: float = 0.145      # cap of the widened NMPC torque bound (platform: 0.15)
    compensate_latency: bool = True   # the adopted NMPC compensates the identified loop delay
    replan: str = "simulation"        # simulation (replan_by_simulation) or ocp (seeded IPOPT OCP)
    ocp_max_iter: int = 200           # IPOPT iterations of the seeded swing-up OCP

    def __post_init__(self) -> None:
        if self.executor not in ("inline", "process"):
            raise ValueError("AdaptationConfig.executor must be 'inline' or 'process', "
                             f"got {self.executor!r}")
        if self.replan not in ("simulation", "ocp"):
            raise ValueError(f"AdaptationConfig.replan must be 'simulation' or 'ocp', got {self.replan!r}")
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("enabled", "executor", "latency_steps", "replan", "compensate_latency",
                          "gravity_factors", "free_anchors"):
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"AdaptationConfig.{f.name} must be a finite number >= 0, got {v!r}")
        if not self.latency_steps or any(int(k) < 0 for k in self.latency_steps):
            raise ValueError("AdaptationConfig.latency_steps must be a non-empty list of delays >= 0")
        if not self.gravity_factors or not all(0.5 < float(k) < 2.0 for k in self.gravity_factors):
            raise ValueError("AdaptationConfig.gravity_factors must be a non-empty list of factors "
                             f"in (0.5, 2), got {self.gravity_factors!r}")
        if self.max_windows < 3:
            raise ValueError(f"AdaptationConfig.max_windows must be >= 3, got {self.max_windows}")
        if self.free_anchor_delays < 1:
            raise ValueError("AdaptationConfig.free_anchor_delays must be >= 1, "
                             f"got {self.free_anchor_delays}")
        if self.switch_after_failures < 1:
            raise ValueError("AdaptationConfig.switch_after_failures must be >= 1")

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> AdaptationConfig:
        check_fields(cls, values, "AdaptationConfig: unknown field(s)")
        v = dict(values)
        if "latency_steps" in v:
            v["latency_steps"] = tuple(int(k) for k in v["latency_steps"])
        if "gravity_factors" in v:
            v["gravity_factors"] = tuple(float(k) for k in v["gravity_factors"])
        for k in ("max_adaptations", "max_identifications", "fit_max_iter", "ocp_max_iter",
                  "switch_after_failures", "max_windows", "free_anchor_delays"):
            if k in v:
                v[k] = int(v[k])
        return cls(**v)


def load_adaptation_config(robot: str, path: str | None = None, **overrides: Any) -> AdaptationConfig:
    """The ``adaptation:`` section of ``dp_nmpc/config/{robot}.yaml`` (or ``path``), then overrides."""
    from .config import load_section

    return load_section(robot, "adaptation", AdaptationConfig.from_dict, path, **overrides)


# ---------------------------------------------------------------------- identification


@dataclass
class Identification:
    """Result of ``identify``: the fitted model, the chosen command delay and the fit costs."""

    params: BaseParams
    latency_steps: int
    cost: float              # per-transition cost of the identified model (kept windows)
    cost_current: float      # the same for the model the controller had
    windows: int
    dropped: int
    fit_time_s: float


def _windows(t: np.ndarray, x: np.ndarray, u: np.ndarray, shift: int, length: int,
             moving: float) -> list[Any]:
    """The log cut into ``length``-step Trajectories, commands delayed by ``shift`` updates."""
    from dp_sysid.trajectory import Trajectory

    us = np.vstack([np.zeros((shift, 2)), u[:len(u) - shift]]) if shift else u
    out = []
    for s in range(shift, len(t) - length, length):
        sl = slice(s, s + length + 1)
        xs = x[sl]
        if not np.isfinite(xs).all() or np.abs(xs[:, 2:]).max() < moving:
            continue
        dt = np.diff(t[sl])
        if dt.min() <= 0 or dt.max() > 5 * np.median(dt):
            continue                                   # a gap in the log: no window across it
        out.append(Trajectory(t=t[sl].copy(), q=xs[:, :2].copy(), dq=xs[:, 2:].copy(),
                              tau=us[sl].copy(), meta={"name": f"w{s}"}))
    return out


def identify(t: np.ndarray, x: np.ndarray, u: np.ndarray, current: BaseParams,
             config: AdaptationConfig) -> Identification | None:
    """Fit the 12 base parameters to a closed-loop log (t (n,), x (n, 4), u (n, 2)).

    None when the log has too few moving windows for a fit.
    """
    from dp_sysid.config import load_fit_config
    from dp_sysid.fit import fit, window_objective

    t0 = time.perf_counter()
    period = float(np.median(np.diff(t)))
    length = max(int(round(config.window_s / period)), 10)
    cfg = load_fit_config(print_level=0, window_steps=length, refine_window_steps=0,
                          velocity_lag_s=0.0, max_substep_s=config.fit_max_substep_s,
                          rest_velocity_rad_s=0.0, min_tail_steps=length, starts=1,
                          max_iter=config.fit_max_iter, free_anchors=config.free_anchors,
                          fallback=False)
    # No link-length prior online: the simulated cells derive from the spec's cell-203 parameters,
    # whose P2 / P5 imply l1 = 54.3 mm, not the hardware's 50 mm (the prior would bias P2 there).
    cfg = dataclasses.replace(cfg, link1_length_m=None)
    anchored = dataclasses.replace(cfg, free_anchors=False)
    fits: list[tuple[float, int, Any, list[Any]]] = []
    for shift in config.latency_steps:
        wins = _windows(t, x, u, int(shift), length, config.moving_rad_s)
        if len(wins) < 3:
            return None
        if len(wins) > config.max_windows:          # evenly over the log: cost grows with windows
            idx = np.unique(np.linspace(0, len(wins) - 1, config.max_windows).round().astype(int))
            wins = [wins[i] for i in idx]
        r = fit(wins, current, anchored, progress=False)
        fits.append((r.cost, int(shift), r.params, wins))
    fits.sort(key=lambda f: f[0])
    if cfg.free_anchors:
        # Free anchors cost ~10x an anchored fit, so only the ``free_anchor_delays`` best delays
        # by the anchored cost get one. Not just the best: that picked 2 instead of 3 updates on
        # a cell-204 pendubot log (4.9 % P2 error; 3 was second). Each starts from its anchored
        # fit: from the controller's model the free-anchor fit can end in a local minimum (a
        # cell-202 acrobot log: cost 8.3 at the true delay against 0.23 at a wrong one).
        best = fits[:config.free_anchor_delays]
        refined = [fit(wins, p0, cfg, progress=False) for _, _, p0, wins in best]
        fits = sorted(((r.cost, shift, r.params, wins) for r, (_, shift, _, wins)
                       in zip(refined, best, strict=True)), key=lambda f: f[0])
    _, shift, p, wins = fits[0]
    # Outliers: windows the fitted model cannot explain (an external push or reset).
    obj = window_objective(wins, cfg)
    mse = obj.trajectory_mse(p.to_vector())
    tot = np.array([float(np.sum(mse[w.name])) for w in wins])
    keep = [w for w, m in zip(wins, tot, strict=True) if m <= config.outlier_factor * np.median(tot)]
    if len(keep) < len(wins) and len(keep) >= 3:
        p = fit(keep, p, cfg, progress=False).params
    obj = window_objective(keep, cfg)
    return Identification(params=p, latency_steps=shift, cost=float(obj.cost(p.to_vector())),
                          cost_current=float(obj.cost(current.to_vector())), windows=len(keep),
                          dropped=len(wins) - len(keep), fit_time_s=time.perf_counter() - t0)


# ---------------------------------------------------------------------- re-planning


def similarity_scales(params: BaseParams, reference_params: BaseParams) -> tuple[float, float]:
    """(time scale sigma, torque scale g): geometric-mean inertia ratio a and gravity ratio g of
    ``params`` to ``reference_params``; sigma = sqrt(a / g).  With M, C scaled by a and G by g,
    x(t) = x_ref(t / sigma) under tau(t) = g tau_ref(t / sigma) solves the new dynamics."""
    v, v0 = params.values(), reference_params.values()
    a = math.exp(float(np.mean([math.log(v[n] / v0[n]) for n in _INERTIA])))
    g = math.exp(float(np.mean([math.log(v[n] / v0[n]) for n in _GRAVITY])))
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


@dataclass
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
    from dp_reference.generate import append_hold
    from dp_reference.ocp import OcpSolution, load_ocp_config, solve_swing_up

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


def simulate_tracking(params: BaseParams, X: np.ndarray, U: np.ndarray, dt: float, config: Any,
                      latency_steps: int, settle_s: float = 1.0, substeps: int = 4,
                      pos_tol_rad: float = 0.8, vel_tol_rad_s: float = 12.0
                      ) -> tuple[bool, np.ndarray, np.ndarray, float]:
    """The NMPC (``config``, model ``params``) tracking (X, U) on a noise-free plant of the same
    ``params`` whose commands arrive ``latency_steps`` updates late.

    Returns (success, x (k+1, 4) states and u (k, 2) applied torques per update, final error):
    success = the recovery's tracking tolerances hold over the swing-up and the state is within
    0.05 rad and 0.5 rad/s of upright ``settle_s`` after the reference reaches the hold.
    """
    from dp_model import BufferedFunction, multi_step_function

    rti = RtiController(params, X, U, dt, config)
    period = config.control_period_s
    n_swing = rti.hold_start
    steps = int(round((n_swing * dt + settle_s) / period))
    f = BufferedFunction(multi_step_function(substeps))
    f.inputs[2][...] = period / substeps
    f.inputs[3][...] = params.to_vector()
    xs = np.zeros((steps + 1, 4))
    us = np.zeros((steps, 2))
    xs[0] = X[:, 0]
    queue = [np.zeros(2)] * int(latency_steps)
    ok = True
    for k in range(steps):
        t = k * period
        x = xs[k]
        if not np.isfinite(x).all() or np.abs(x[2:]).max() > 40.0:
            ok = False
            break
        r = reference_at(X, dt, t)
        ep = np.abs(_wrap(x[:2] - r[:2]))
        if t < n_swing * dt and (ep.max() > pos_tol_rad or np.abs(x[2:] - r[2:]).max() > vel_tol_rad_s):
            ok = False
            break
        u, _ = rti.step(t, x)
        queue.append(np.asarray(u, dtype=float).copy())
        ua = queue.pop(0)
        us[k] = ua
        f.inputs[0][...] = x
        f.inputs[1][...] = ua
        f()
        xs[k + 1] = f.outputs[0]
    xe = xs[min(k + 1, steps)] if ok else xs[k]
    err = float(max(abs(_wrap(xe[0] - math.pi)), abs(_wrap(xe[1]))))
    ok = ok and err < 0.05 and float(np.abs(xe[2:]).max()) < 0.5
    return ok, xs, us, err


def reference_from_simulation(xs: np.ndarray, us: np.ndarray, period: float, dt: float,
                              swing_up_nodes: int, hold_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Node states (every dt) and node-averaged applied torques of a simulated swing-up, plus the
    upright hold: a reference the simulated model follows exactly under its own feedback."""
    from dp_reference.generate import append_hold

    r = int(round(dt / period))
    m = int(swing_up_nodes)
    Xn = xs[:m * r + 1:r].T.copy()
    Un = us[:m * r].reshape(m, r, 2).mean(axis=1).T.copy()
    return append_hold(Xn, Un, hold_s, dt)


def replan_by_simulation(params: BaseParams, latency_steps: int, X: np.ndarray, U: np.ndarray,
                         swing_up_nodes: int, dt: float, reference_params: BaseParams, config: Any,
                         time_factors: tuple[float, ...] = (1.0, 1.03, 0.97, 1.06, 0.94, 1.1, 0.9)
                         ) -> Replan:
    """A reference for ``params`` without an OCP: the current reference scaled by the similarity
    transform (times ``time_factors`` in turn) is tracked by the NMPC on a simulated plant of the
    identified model; the first candidate that swings up and settles becomes the new reference
    (its simulated node states and torques), re-checked once by simulation."""
    t0 = time.perf_counter()
    sigma0, g = similarity_scales(params, reference_params)
    hold_s = (X.shape[1] - 1 - swing_up_nodes) * dt
    from dp_reference.generate import append_hold

    period = config.control_period_s
    status = "no candidate swung up in simulation"
    best: tuple[float, np.ndarray, np.ndarray, float] | None = None
    for k in time_factors:
        sigma = sigma0 * k
        Xs, Us = scaled_reference(X, U, swing_up_nodes, dt, sigma, g)
        bound = float(np.max(config.torque_upper()))
        Us = np.clip(Us, -bound, bound)
        Xh, Uh = append_hold(Xs, Us, hold_s, dt)
        ok, xs, us, err = simulate_tracking(params, Xh, Uh, dt, config, latency_steps)
        if best is None or err < best[0]:
            best = (err, Xh, Uh, sigma)
        if not ok:
            continue
        Xn, Un = reference_from_simulation(xs, us, period, dt, Us.shape[1], hold_s)
        ok2, _, _, err2 = simulate_tracking(params, Xn, Un, dt, config, latency_steps)
        if ok2:
            return Replan(X=Xn, U=Un, converged=True, status=f"simulated swing-up (time factor {k:g}, "
                          f"final error {err2:.3f} rad)", sigma=sigma, torque_scale=g,
                          duration_s=Us.shape[1] * dt, solve_time_s=time.perf_counter() - t0)
        status = f"time factor {k:g}: its simulated trajectory did not re-track (error {err2:.3f} rad)"
    assert best is not None
    _, Xh, Uh, sigma = best
    return Replan(X=Xh, U=Uh, converged=False, status=status + "; scaled reference used", sigma=sigma,
                  torque_scale=g, duration_s=(swing_up_nodes * sigma) * dt,
                  solve_time_s=time.perf_counter() - t0)


def adopted_nmpc_overrides(ident: Identification, reference_params: BaseParams, nmpc_config: Any,
                           config: AdaptationConfig) -> dict[str, float]:
    """NMPC settings for the identified cell: the loop delay compensated, and the torque and
    velocity bounds widened by the similarity scales (a cell with 10 % more gravity needs 10 %
    more torque for the same swing-up, one with a faster time scale proportionally higher
    speeds), capped at ``max_torque_nm`` below the platform's 0.15 N m."""
    out: dict[str, float] = {}
    period = nmpc_config.control_period_s
    if config.compensate_latency:
        out["latency_compensation_s"] = max(ident.latency_steps, 1) * period
    sigma, g = similarity_scales(ident.params, reference_params)
    out["main_torque_limit_nm"] = min(nmpc_config.main_torque_limit_nm * max(g, 1.0), config.max_torque_nm)
    out["velocity_max_rad_s"] = nmpc_config.velocity_max_rad_s * max(1.0 / sigma, 1.0)
    return out


def warm_up() -> bool:
    """Build the identification's compiled functions in this process (child-process safe)."""
    from dp_sysid.objective import build_step_functions

    return build_step_functions()


def _identification_pool() -> ProcessPoolExecutor:
    import multiprocessing as mp

    return ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"))


def commission(t: np.ndarray, x: np.ndarray, u: np.ndarray, current: BaseParams, robot: str,
               mode: str, X: np.ndarray, U: np.ndarray, swing_up_nodes: int, dt: float,
               reference_params: BaseParams, config: AdaptationConfig, nmpc_config: Any = None,
               failing: bool = False, alternatives: bool = True) -> dict[str, Any]:
    """Identify, and re-plan if the identified model is clearly better (child-process safe).

    ``failing``: the controller's current swing-ups keep failing; then any identified model that
    explains the data better than the current one is adopted (a fit from more data, its
    re-planned references differ), without the ``min_improvement`` and ``min_param_change``
    margins.  ``alternatives`` false: only the first gravity factor's reference is planned (the
    controller adopts it at once and plans the others with ``plan_alternatives`` meanwhile).
    """
    t_start, cpu_start = time.perf_counter(), time.process_time()
    if nmpc_config is None:
        from .config import load_config

        nmpc_config = load_config(robot, mode)
    ident = identify(t, x, u, current, config)
    out: dict[str, Any] = {"identified": ident is not None}
    if ident is None:
        out["reason"] = "too few moving windows"
    else:
        out.update({"latency_steps": ident.latency_steps, "cost": ident.cost,
                    "cost_current": ident.cost_current, "windows": ident.windows,
                    "dropped": ident.dropped, "fit_time_s": ident.fit_time_s,
                    "params": ident.params.values()})
        v, v0 = ident.params.values(), current.values()
        change = max(abs(v[n] / v0[n] - 1.0) for n in (*_INERTIA, *_GRAVITY))
        out["max_inertia_gravity_change"] = change
        better = ((ident.cost < config.min_improvement * ident.cost_current
                   and change >= config.min_param_change)
                  or (failing and ident.cost < ident.cost_current))
        out["adopt"] = bool(better)
        out["failing"] = bool(failing)
        if not better:
            out["reason"] = (f"identified model not clearly different: cost {ident.cost:.4g} vs "
                             f"{ident.cost_current:.4g} (adopt below {config.min_improvement:g} x), largest "
                             f"inertia/gravity change {change:.1%} (adopt from "
                             f"{config.min_param_change:.0%})")
        else:
            overrides = adopted_nmpc_overrides(ident, reference_params, nmpc_config, config)
            out["nmpc_overrides"] = overrides
            nmpc_config = dataclasses.replace(nmpc_config, **overrides)
            factors = tuple(config.gravity_factors)
            planned = factors if alternatives else factors[:1]
            rps = [_plan_candidate(ident.params, k, ident.latency_steps, robot, mode, X, U,
                                   swing_up_nodes, dt, reference_params, nmpc_config, config)
                   for k in planned]
            rp = rps[0][1]
            out["alternatives"] = [_alternative(k, pk, r) for k, (pk, r)
                                   in zip(planned[1:], rps[1:], strict=True)]
            out["alternatives_pending"] = list(factors[len(planned):])
            out.update({"X": rp.X, "U": rp.U, "replan": config.replan,
                        "replan_converged": rp.converged, "replan_status": rp.status,
                        "sigma": rp.sigma, "torque_scale": rp.torque_scale,
                        "swing_up_s": rp.duration_s, "replan_time_s": rp.solve_time_s})
    out["wall_s"] = time.perf_counter() - t_start
    out["cpu_s"] = time.process_time() - cpu_start
    return out


def _plan_candidate(params: BaseParams, k: float, latency_steps: int, robot: str, mode: str,
                    X: np.ndarray, U: np.ndarray, swing_up_nodes: int, dt: float,
                    reference_params: BaseParams, nmpc_config: Any, config: AdaptationConfig
                    ) -> tuple[BaseParams, Replan]:
    """The identified model with its gravity terms x ``k``, and its re-planned reference."""
    pk = params if k == 1.0 else params.scaled(P4=k, P5=k)
    if config.replan == "simulation":
        return pk, replan_by_simulation(pk, latency_steps, X, U, swing_up_nodes, dt,
                                        reference_params, nmpc_config)
    return pk, replan(pk, robot, mode, X, U, swing_up_nodes, dt, reference_params, config.ocp_max_iter)


def _alternative(k: float, pk: BaseParams, r: Replan) -> dict[str, Any]:
    return {"X": r.X, "U": r.U, "params": pk.values(), "gravity_factor": k,
            "replan_status": r.status, "sigma": r.sigma}


def plan_alternatives(params: dict[str, float], factors: list[float], latency_steps: int, robot: str,
                      mode: str, X: np.ndarray, U: np.ndarray, swing_up_nodes: int, dt: float,
                      reference_params: BaseParams, nmpc_config: Any, config: AdaptationConfig
                      ) -> dict[str, Any]:
    """The references of the other gravity factors of an adopted identification (``params``:
    its values; ``nmpc_config``: with its overrides), as ``commission``'s ``alternatives``;
    child-process safe."""
    cpu_start = time.process_time()
    p = BaseParams(**params)
    alts = [_alternative(k, *_plan_candidate(p, k, latency_steps, robot, mode, X, U, swing_up_nodes,
                                             dt, reference_params, nmpc_config, config))
            for k in factors]
    return {"alternatives": alts, "cpu_s": time.process_time() - cpu_start}


# ---------------------------------------------------------------------- the controller


@dataclass
class Candidate:
    """One (model, reference, NMPC settings) the controller can swing up with, and its record.

    ``tries`` / ``successes``: swing-ups started with it / that reached the upright hold;
    ``streak``: lost swing-ups in a row since it was last chosen or last succeeded.
    """

    label: str
    params: BaseParams
    X: np.ndarray
    U: np.ndarray
    overrides: dict[str, float]
    rti: RtiController | None = None
    tries: int = 0
    successes: int = 0
    streak: int = 0

    @property
    def score(self) -> float:
        """Laplace estimate of its swing-up success rate, (successes + 1) / (tries + 2)."""
        return (self.successes + 1) / (self.tries + 2)

    def record(self) -> dict[str, Any]:
        return {"label": self.label, "tries": self.tries, "successes": self.successes}


class AdaptiveController(RecoveringController):
    """``RecoveringController`` that identifies its cell online and re-plans (module docstring).

    Parameters as ``RecoveringController``, plus ``adaptation`` (AdaptationConfig) and
    ``swing_up_nodes`` (the reference's swing-up length; default: the RTI's hold start).  The
    model the reference was computed for is the RTI's ``params``.
    """

    def __init__(self, rti: RtiController, robot: str | None = None, config: Any = None,
                 start_mode: str | None = None, adaptation: AdaptationConfig | None = None,
                 swing_up_nodes: int | None = None) -> None:
        self.adaptation = adaptation or AdaptationConfig(enabled=True)
        self._base_rti = rti
        self._base_nodes = int(swing_up_nodes if swing_up_nodes is not None else rti.hold_start)
        period = rti.config.control_period_s
        self._cap = int(math.ceil(self.adaptation.max_data_s / period)) + 1
        self._pool: ProcessPoolExecutor | None = None
        super().__init__(rti, robot, config, start_mode)
        if self.adaptation.enabled:
            # Compile the fit now, before the run: in the first identification it cost ~2.6 s
            # (in real time: 2.6 s later adopted; in lock-step simulation it was charged to the
            # first trial of each benchmark worker only).
            if self.adaptation.executor == "process":
                self._pool = _identification_pool()
                self._pool.submit(warm_up)
            else:
                warm_up()

    def reset(self) -> None:
        if getattr(self, "_base_rti", None) is not None and self.rti is not self._base_rti:
            self.use_rti(self._base_rti)
        super().reset()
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
        self._pending: Future | dict[str, Any] | None = None
        self._ready_at = math.inf
        self._alt_pending: Future | dict[str, Any] | None = None
        self._alt_ready_at = math.inf
        self._alt_labels: list[str] = []
        self._alt_record: dict[str, Any] = {}
        self._alt_overrides: dict[str, Any] = {}
        self._last_launch = -math.inf
        self.adaptations: list[dict[str, Any]] = []
        self._adopted = 0
        self._want_identification = False
        self._just_done: dict[str, Any] | None = None

    def _enter(self, t: float, mode: str, reason: str) -> None:
        if self.mode == SWING_UP and mode in (BRAKE, HOLD):
            cand = self.candidates[self._current]
            cand.tries += 1
            if mode == HOLD:
                cand.successes += 1
                cand.streak = 0
                self._want_identification = False
            else:
                cand.streak += 1
                self._lost_swing_ups += 1
        super()._enter(t, mode, reason)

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
        self.use_rti(cand.rti)

    def _maybe_switch(self, t: float) -> None:
        """After ``switch_after_failures`` lost swing-ups in a row, the best other candidate by its
        Laplace success estimate (the newest among equals) takes over; if no other candidate has
        succeeded more often than failed, the controller also identifies again."""
        if (self.mode != BRAKE or not self.failing or len(self.candidates) < 2
                or self._alt_pending is not None):     # the alternatives are coming: wait for them
            return
        others = [i for i in range(len(self.candidates)) if i != self._current]
        if not any(self.candidates[i].successes and self.candidates[i].score >= 0.5 for i in others):
            # More data gives a better fit (the first, from 4 s, was 1-4 % off on the cell-201
            # benchmark logs): identify again while the untried candidates are tried.
            self._want_identification = True
        best = max(others, key=lambda i: (self.candidates[i].score, i))
        cur = self.candidates[self._current]
        self._use_candidate(best)
        rec = {"t": float(t), "event": "switch", "from": cur.record(), "to": self.candidates[best].label,
               "reason": f"{cur.label}: {cur.streak} lost swing-ups in a row "
                         f"({cur.successes}/{cur.tries} upright)"}
        self.switches.append(rec)
        # "adopted" + "params": the node publishes the model on /controller/model and the
        # lock-step loop hands it to the estimator, as for an adopted identification.
        self._just_done = {**rec, "adopted": True, "params": self.candidates[best].params.values()}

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

    def _launch(self, t: float, failing: bool = False) -> None:
        c = self.adaptation
        tl, xl, ul = self.log_arrays()
        base = self._base_rti
        args = (tl, xl, ul, self.rti.params, self.robot.name, base.config.mode, base.X_ref,
                base.U_ref, self._base_nodes, base.dt, base.params, c, base.config, failing)
        self._last_launch = t
        self.adaptations.append({"t_launch": float(t), "state": "running"})
        self._pending, self._ready_at = self._run(t, commission, *args, alternatives=False)

    def _run(self, t: float, fn: Any, *args: Any, **kw: Any) -> tuple[Future | dict[str, Any], float]:
        """``fn(*args, **kw)`` in the identification process (ready when done) or inline (ready
        once its CPU time ``cpu_s`` has passed in simulated time): (pending, ready at)."""
        if self.adaptation.executor == "process":
            if self._pool is None:
                self._pool = _identification_pool()
            return self._pool.submit(fn, *args, **kw), t
        out = fn(*args, **kw)
        return out, t + float(out["cpu_s"])

    @staticmethod
    def _take(pending: Future | dict[str, Any], failed: Any) -> dict[str, Any] | None:
        """The result of ``pending``; None while its process still works; ``failed(error)`` if
        it raised (a failed identification never stops the loop)."""
        if not isinstance(pending, Future):
            return pending
        if not pending.done():
            return None
        try:
            return pending.result()
        except Exception as e:
            return failed(f"{type(e).__name__}: {e}")

    def _alternative_candidate(self, label: str, r: dict[str, Any], t: float,
                               overrides: dict[str, Any]) -> Candidate:
        pj = BaseParams(**r["params"], provenance={
            "source": f"online identification, gravity terms x {r.get('gravity_factor', 1.0):g}",
            "t": float(t)})
        return Candidate(label, pj, r["X"], r["U"], overrides)

    def _launch_alternatives(self, t: float, res: dict[str, Any], labels: list[str]) -> None:
        """Plan the other gravity factors' references of the adopted ``res`` (adopted already
        with its first): they are needed only after ``switch_after_failures`` lost swing-ups,
        and planning them first delayed the adoption by 2-3 s of CPU each."""
        base = self._base_rti
        cfg = dataclasses.replace(base.config, **dict(res.get("nmpc_overrides", {})))
        args = (res["params"], list(res["alternatives_pending"]), int(res["latency_steps"]),
                self.robot.name, base.config.mode, base.X_ref, base.U_ref, self._base_nodes,
                base.dt, base.params, cfg, self.adaptation)
        self._alt_labels = labels
        self._alt_pending, self._alt_ready_at = self._run(t, plan_alternatives, *args)

    def _poll_alternatives(self, t: float) -> None:
        if self._alt_pending is None or t < self._alt_ready_at:
            return
        # A failure leaves the adopted candidate in use, without alternatives.
        out = self._take(self._alt_pending, lambda err: {"alternatives": [], "error": err})
        if out is None:
            return
        self._alt_pending = None
        rec = self._alt_record
        for label, r in zip(self._alt_labels, out["alternatives"], strict=False):
            self.candidates.append(self._alternative_candidate(label, r, t, dict(self._alt_overrides)))
        rec["candidates"] = rec.get("candidates", 1) + len(out["alternatives"])
        rec["alternatives_t_ready"] = float(t)
        rec["alternatives_cpu_s"] = out.get("cpu_s")
        if "error" in out:
            rec["alternatives_error"] = out["error"]

    def _poll(self, t: float) -> None:
        """Adopt a finished identification (only while braking: the RTI is idle then)."""
        if self._pending is None or t < self._ready_at or self.mode != BRAKE:
            return
        res = self._take(self._pending, lambda err: {"identified": False, "reason": err})
        if res is None:
            return
        self._pending = None
        rec = self.adaptations[-1]
        rec.update({k: v for k, v in res.items() if k not in ("X", "U", "alternatives",
                                                              "alternatives_pending")})
        rec.update({"state": "done", "t_ready": float(t), "adopted": False})
        self._just_done = rec
        if res.get("adopt"):
            params = BaseParams(**res["params"], provenance={"source": "online identification",
                                                             "t": float(t)})
            ov = dict(res.get("nmpc_overrides", {}))
            self._adopted += 1
            first = len(self.candidates)
            refs = [{"X": res["X"], "U": res["U"], "params": None}, *res.get("alternatives", [])]
            for j, r in enumerate(refs):
                label = f"id{self._adopted}.{j}"
                self.candidates.append(Candidate(label, params, r["X"], r["U"], ov) if r["params"] is None
                                       else self._alternative_candidate(label, r, t, ov))
            prev = self.candidates[self._current]
            self._use_candidate(first)
            self._want_identification = False
            self._lost_swing_ups = 0
            rec["adopted"] = True
            rec["candidates"] = len(refs)
            rec["replaced"] = prev.record()
            pending = res.get("alternatives_pending") or []
            if pending:
                self._alt_record, self._alt_overrides = rec, ov
                self._launch_alternatives(t, res, [f"id{self._adopted}.{len(refs) + j}"
                                                   for j in range(len(pending))])

    def _maybe_launch(self, t: float) -> None:
        """Identify after the first lost swing-up; once a model is adopted, only when the candidate
        in use keeps failing and no other candidate has succeeded more often than failed (a
        working candidate is never replaced by an untried one)."""
        c = self.adaptation
        wanted = self._lost_swing_ups > 0 if self._adopted == 0 else self._want_identification
        if (not c.enabled or self._pending is not None or self.mode != BRAKE or not wanted
                or self._adopted >= c.max_adaptations
                or len(self.adaptations) >= c.max_identifications
                or t - self._last_launch < c.min_gap_s or self._moving_s() < c.min_data_s):
            return
        self._lost_swing_ups = 0
        self._launch(t, failing=self._adopted > 0)
        self._want_identification = False

    def feedback(self, t: float, x: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        if self.adaptation.enabled:
            self._poll(t)
            self._poll_alternatives(t)
            self._maybe_switch(t)
        u, info = super().feedback(t, x)
        info["adaptation"], self._just_done = self._just_done, None   # once, for /controller/mode
        if self.adaptation.enabled:
            xa = np.asarray(x, dtype=float).reshape(-1)
            if xa.shape == (4,) and np.isfinite(xa).all():
                self._record(t, xa, u)
            self._maybe_launch(t)
        return u, info

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None


__all__ = ["AdaptationConfig", "AdaptiveController", "Candidate", "Identification", "Replan",
           "adopted_nmpc_overrides", "commission", "identify", "load_adaptation_config",
           "plan_alternatives", "replan",
           "replan_by_simulation", "scaled_reference", "similarity_scales",
           "simulate_tracking", "warm_up"]
