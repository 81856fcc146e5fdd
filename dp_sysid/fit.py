"""The spec's identification: re-anchored RK4 simulation-error minimisation over measured steps.

Stage 1 (the spec's method): every training trajectory is cut into windows of
``window_steps`` (80) measured steps; each window starts at the measured state and is
simulated with the measured step lengths and torques (RK4, ``dp_model.rk4_expr``; measured
steps longer than ``max_substep_s`` split into RK4 substeps, see ``objective``). The wrapped
angle and velocity errors, divided by the residual scales, are the least-squares residuals.
All 12 parameters are fitted by IPOPT with box bounds, parameter scaling, mass-matrix
positivity constraints and the exact Gauss-Newton Hessian J^T J; when IPOPT fails (an error
status or no decrease), scipy ``least_squares(method='trf')`` takes over.

Stage 2 (``refine_window_steps`` > 0): the same minimisation from the stage-1 result with
windows of ``refine_window_steps`` steps (the default is longer than any trajectory: one
window per trajectory, i.e. full open-loop rollouts, angle residuals only, each trajectory
weighted alike), which weights the long-horizon error that the 80-step windows only see in
pieces. The full-rollout objective is not convex: it has several shallow local minima close to
the stage-1 result (docs/decisions/0018-stage2-two-solvers.md). Stage 2 therefore runs once
per solver in ``refine_solvers`` (IPOPT, trf) from the stage-1 result, and each run is a
candidate for the training-score selection below.

``free_anchors`` (off by default, on in the controller's online identification): each stage-1
window's initial state is estimated with the parameters, the measured state being one more
residual (variable projection, ``Objective``). A window started at a noisy measured velocity
drifts, and the parameters absorb the drift; with 0.08 rad/s velocity noise on a synthetic 4-s
log, the largest P1..P6 error is 1.0 % anchored and 0.005 % with free anchors
(``tests/test_sysid_objective.py``).

``link1_length_m`` (0.05 m in the shipped config, off in ``FitConfig()``): a Gaussian prior on
the link-1 length l1 = g P2 / P5 (``objective.LinkLengthPrior``), one more residual in both
stages. The data fix P2 only through the fastest motion; the prior keeps l1 near the drawing's
value without them (docs/decisions/0019-link1-length-prior.md).

The fit uses the hardware velocities advanced by ``velocity_lag_s`` (they lag the true ones by
about 3 ms); the training score below uses the recordings as they are.

Starts: the initial parameters, any ``extra_inits`` and ``starts - 1`` random perturbations.
Every start gives a stage-1 candidate and (if on) one stage-2 candidate per refine solver.
The candidate returned is the one with the lowest TRAINING score: the mean over the training
trajectories and both joints of the full-rollout angle RMSE (``validate.rollout_rmse``, the
validation metric applied to the training data) with ``select: train_rollout``, or the lowest
stage-1 cost with ``select: cost``.
Validation trajectories are never seen by the fit.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Any

import casadi as ca
import numpy as np
from scipy.optimize import least_squares

from dp_model import NP, PARAM_NAMES, BaseParams, ParamsError

from .config import FitConfig
from .objective import Objective, WindowSet, build_windows, step_functions
from .trajectory import SysidError, Trajectory

#: Floors of the parameter scales (SI units, PARAM_NAMES order) for values near zero.
SCALE_FLOOR = np.array([1e-5, 1e-5, 1e-5, 1e-3, 1e-3, 1e-5, 1e-5, 1e-5, 1e-4, 1e-4, 1e-7, 1e-7])

#: IPOPT statuses treated as failure (trf fallback).
_IPOPT_FAIL = ("Error_In_Step_Computation", "Restoration_Failed", "Invalid_Number_Detected",
               "Not_Enough_Degrees_Of_Freedom", "Infeasible_Problem_Detected",
               "Internal_Error", "Unrecoverable_Exception",
               "Invalid_Problem_Definition", "Invalid_Option", "Insufficient_Memory")


@dataclass
class FitResult:
    """Fitted parameters with the solver record and identifiability summary."""

    params: BaseParams
    cost: float
    cost_init: float
    solver: str
    status: str
    iterations: int
    fit_time_s: float
    n_transitions: int
    counts: list[dict[str, Any]]
    fisher: dict[str, Any]
    history: list[dict[str, Any]] = field(default_factory=list)
    selected: dict[str, Any] = field(default_factory=dict)
    train_rollout_rmse_deg: dict[str, list[float]] = field(default_factory=dict)


def param_bounds(init: np.ndarray, cfg: FitConfig) -> tuple[np.ndarray, np.ndarray]:
    """Box bounds in SI units: inertia/gravity [lower, upper] x init; friction [0, friction_upper]."""
    lo = np.zeros(NP)
    hi = np.zeros(NP)
    lo[:6] = cfg.lower_factor * np.abs(init[:6])
    hi[:6] = cfg.upper_factor * np.abs(init[:6])
    hi[6:] = np.maximum(np.asarray(cfg.friction_upper, dtype=float), 2 * init[6:])
    return lo, hi


def _pd_constraints(p: Any) -> Any:
    """M11 and det M at cos q2 = +-1 (must be > 0), divided by the typical magnitudes."""
    out = []
    for c in (-1.0, 1.0):
        m11 = p[0] + 2 * p[1] * c
        m12 = p[2] + p[1] * c
        out += [m11 / 1e-4, (m11 * p[5] - m12**2) / 1e-8]
    return ca.vertcat(*out)


class _GNCache:
    """Gauss-Newton terms at the last point asked for (IPOPT wants f, grad f, Hessian there),
    and the lowest-cost valid point evaluated so far (IPOPT returns its last iterate)."""

    def __init__(self, obj: Objective, sc: np.ndarray) -> None:
        self.obj, self.sc = obj, sc
        self._key: bytes | None = None
        self._val: tuple[float, np.ndarray, np.ndarray] | None = None
        self.best: tuple[float, np.ndarray] = (math.inf, np.zeros(NP))

    def _seen(self, c: float, p: np.ndarray) -> None:
        if c < self.best[0] and _valid(p):
            self.best = (c, p.copy())

    def gn(self, th: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        th = np.ascontiguousarray(th, dtype=float).ravel()
        if th.tobytes() != self._key:
            c, g, H = self.obj.gauss_newton(th * self.sc)
            self._key, self._val = th.tobytes(), (c, g * self.sc, H * np.outer(self.sc, self.sc))
            self._seen(c, th * self.sc)
        assert self._val is not None
        return self._val

    def cost(self, th: np.ndarray) -> float:
        th = np.ascontiguousarray(th, dtype=float).ravel()
        if th.tobytes() == self._key and self._val is not None:
            return self._val[0]
        c = self.obj.cost(th * self.sc)
        self._seen(c, th * self.sc)
        return c


class _Callback(ca.Callback):
    """A NumPy function as a CasADi Function (optionally with a Jacobian callback)."""

    def __init__(self, name: str, fn: Any, ins: list[tuple[int, int]], outs: list[ca.Sparsity],
                 jac: Any = None) -> None:
        ca.Callback.__init__(self)
        self._fn, self._ins, self._outs, self._jac_fn = fn, ins, outs, jac
        self._jac_cb: _Callback | None = None
        self.construct(name, {})

    def get_n_in(self) -> int:
        return len(self._ins)

    def get_n_out(self) -> int:
        return len(self._outs)

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(*self._ins[i])

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        return self._outs[i]

    def eval(self, args: list[Any]) -> list[Any]:
        return self._fn(*[np.asarray(a) for a in args])

    def has_jacobian(self) -> bool:
        return self._jac_fn is not None

    def get_jacobian(self, name: str, inames: Any, onames: Any, opts: Any) -> ca.Function:
        n = self._ins[0][0]
        jf = self._jac_fn
        self._jac_cb = _Callback(name, lambda th, _f: [jf(th)], [(n, 1), (1, 1)],
                                 [ca.Sparsity.dense(1, n)])
        return self._jac_cb


def _solve_ipopt(obj: Objective, p0: np.ndarray, sc: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                 max_iter: int, cfg: FitConfig) -> tuple[np.ndarray, str, int, bool]:
    """IPOPT on theta = p / sc with the Gauss-Newton Hessian (one J evaluation per iterate)."""
    cache = _GNCache(obj, sc)
    n, ng = NP, 4
    f_cb = _Callback("sysid_f", lambda th: [cache.cost(th)], [(n, 1)], [ca.Sparsity.dense(1, 1)],
                     jac=lambda th: cache.gn(th)[1][None, :])
    grad_cb = _Callback("sysid_grad_f", lambda th, _p: [cache.gn(th)[0], cache.gn(th)[1][:, None]],
                        [(n, 1), (0, 1)], [ca.Sparsity.dense(1, 1), ca.Sparsity.dense(n, 1)])

    def hess(th: np.ndarray, _p: Any, lam_f: np.ndarray, _lam_g: Any) -> list[np.ndarray]:
        return [np.triu(float(np.asarray(lam_f).ravel()[0]) * cache.gn(th)[2])]

    hess_cb = _Callback("sysid_hess_l", hess, [(n, 1), (0, 1), (1, 1), (ng, 1)],
                        [ca.Sparsity.upper(n)])
    th = ca.MX.sym("theta", n)
    nlp = {"x": th, "f": f_cb(th), "g": _pd_constraints(th * sc)}
    opts = {"ipopt.print_level": int(cfg.print_level), "print_time": False,
            "ipopt.max_iter": int(max_iter), "ipopt.tol": float(cfg.tol),
            "ipopt.acceptable_tol": 1e2, "ipopt.acceptable_iter": 4,
            "ipopt.acceptable_obj_change_tol": float(cfg.ftol_rel), "ipopt.mu_strategy": "adaptive",
            "ipopt.nlp_scaling_method": "gradient-based", "ipopt.sb": "yes",
            "ipopt.bound_push": 1e-8, "ipopt.bound_frac": 1e-8, "ipopt.bound_relax_factor": 0.0,
            "grad_f": grad_cb, "hess_lag": hess_cb, "calc_lam_p": False}
    solver = ca.nlpsol("sysid", "ipopt", nlp, opts)
    try:
        sol = solver(x0=np.clip(p0, lo, hi) / sc, lbx=lo / sc, ubx=hi / sc, lbg=1e-3, ubg=np.inf)
        p_hat = np.asarray(sol["x"]).ravel() * sc
        st = solver.stats()
        status, iters = str(st.get("return_status")), int(st.get("iter_count", 0))
    except RuntimeError as e:                                      # callback raised
        p_hat, status, iters = p0.copy(), f"ipopt error: {e}".splitlines()[0][:200], 0
    ok = status not in _IPOPT_FAIL and not status.startswith("ipopt error")
    p_hat = np.clip(p_hat, lo, hi)
    if cache.best[0] < obj.cost(p_hat) if _valid(p_hat) else math.isfinite(cache.best[0]):
        p_hat = np.clip(cache.best[1], lo, hi)                     # best point IPOPT evaluated
    return p_hat, status, iters, ok


def _solve_trf(obj: Objective, p0: np.ndarray, sc: np.ndarray, lo: np.ndarray, hi: np.ndarray,
               max_iter: int, cfg: FitConfig) -> tuple[np.ndarray, str, int, bool]:
    memo: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    def rj(th: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k = th.tobytes()
        if k not in memo:
            memo.clear()
            memo[k] = obj.residual_jacobian(th * sc)
        return memo[k]

    res = least_squares(lambda th: rj(th)[0], np.clip(p0, lo, hi) / sc,
                        jac=lambda th: rj(th)[1] * sc, bounds=(lo / sc, hi / sc), method="trf",
                        x_scale="jac", max_nfev=int(max_iter) * 2, ftol=1e-12, xtol=1e-10,
                        gtol=1e-10, verbose=1 if cfg.print_level else 0)
    return np.clip(res.x * sc, lo, hi), f"trf: {res.message}", int(res.nfev), bool(res.status > 0)


def _valid(p: np.ndarray) -> bool:
    try:
        BaseParams.from_vector(p)
    except ParamsError:
        return False
    return True


def _minimise(obj: Objective, p0: np.ndarray, sc: np.ndarray, lo: np.ndarray, hi: np.ndarray,
              max_iter: int, cfg: FitConfig) -> tuple[np.ndarray, str, str, int, float]:
    """IPOPT (or trf) with the trf fallback; returns (p, solver, status, iterations, cost)."""
    c0 = obj.cost(np.clip(p0, lo, hi))
    solver = cfg.solver
    if solver == "ipopt":
        p, status, iters, ok = _solve_ipopt(obj, p0, sc, lo, hi, max_iter, cfg)
        cost = obj.cost(p) if _valid(p) else math.inf
        if (not ok or not cost < c0) and cfg.fallback:
            p2, st2, it2, _ = _solve_trf(obj, p if cost < c0 else p0, sc, lo, hi, max_iter, cfg)
            c2 = obj.cost(p2) if _valid(p2) else math.inf
            status = f"ipopt: {status}; fallback {st2}"
            iters += it2
            if c2 < cost:
                p, cost, solver = p2, c2, "ipopt+trf"
    else:
        p, status, iters, _ = _solve_trf(obj, p0, sc, lo, hi, max_iter, cfg)
        cost = obj.cost(p) if _valid(p) else math.inf
    return p, solver, status, iters, cost


def _irls_factors(obj: Objective, p: np.ndarray, floor_deg: float = 0.1) -> dict[str, np.ndarray]:
    """Weights that turn the squared-error cost into the mean per-trajectory, per-joint angle
    RMSE at ``p`` (iteratively reweighted least squares: w_ij^2 = n / (n_i T 2) a / RMSE_ij)."""
    mse = obj.trajectory_mse(p)
    n_i = {c["bag"]: c["used"] for c in obj.ws.counts}
    n, T = sum(n_i.values()), len(mse)
    a = 1.0 / (obj.s[0] * math.sqrt(max(obj.ws.n_transitions, 1)))           # angle scale, rad
    out = {}
    for nm, m in mse.items():
        rmse = np.maximum(np.sqrt(m[:2]), math.radians(floor_deg))
        w2 = n / (n_i[nm] * T * 2) * a / rmse
        out[nm] = np.r_[np.sqrt(w2), 1.0, 1.0]
    return out


def _refine(obj: Objective, p1: np.ndarray, sc: np.ndarray, lo: np.ndarray, hi: np.ndarray,
            cfg: FitConfig) -> tuple[np.ndarray, str, str, int, float]:
    """Stage 2: least squares (``mse``) or IRLS rounds for the sum of RMSEs (``rmse``)."""
    if cfg.refine_objective == "mse":
        return _minimise(obj, p1, sc, lo, hi, cfg.refine_max_iter, cfg)
    p, statuses, iters, solver, cost = p1, [], 0, cfg.solver, math.inf
    for _ in range(max(cfg.refine_rounds, 1)):
        obj.reweight(_irls_factors(obj, p))
        p, solver, st, it, cost = _minimise(obj, p, sc, lo, hi, cfg.refine_max_iter, cfg)
        statuses.append(st)
        iters += it
    return p, solver, f"IRLS x{len(statuses)}: " + " | ".join(statuses), iters, cost


def training_score(trajs: list[Trajectory], p: np.ndarray) -> tuple[float, dict[str, list[float]]]:
    """Mean full-rollout angle RMSE (deg) over the training trajectories and both joints."""
    from .validate import rollout_rmse

    params = BaseParams.from_vector(p)
    per = {t.name: [float(v) for v in rollout_rmse(t, params)[0]] for t in trajs}
    vals = np.array(list(per.values()))
    score = float(vals.mean()) if np.all(np.isfinite(vals)) else math.inf
    return score, per


def fisher_summary(jtj: np.ndarray, weak_vif: float = 10.0) -> dict[str, Any]:
    """Normalised Fisher information F_n = D^-1/2 J^T J D^-1/2 (D = diag J^T J).

    Returns its condition number, the variance-inflation factor (F_n^-1)_ii of each parameter
    (1 = sensitivity orthogonal to all others) and the weakly identifiable ones (VIF above
    ``weak_vif``). A collinearity diagnostic, not a confidence interval.
    """
    d = np.sqrt(np.maximum(np.diag(jtj), 1e-300))
    fn = jtj / np.outer(d, d)
    ev = np.linalg.eigvalsh(fn)
    cond = float(ev[-1] / max(ev[0], 1e-300))
    try:
        vif = np.diag(np.linalg.inv(fn))
    except np.linalg.LinAlgError:
        vif = np.full(NP, np.inf)
    order = np.argsort(-vif)
    weak = [PARAM_NAMES[i] for i in order if vif[i] > weak_vif]
    return {"normalized_condition_number": cond,
            "vif": {PARAM_NAMES[i]: float(vif[i]) for i in range(NP)},
            "weak_parameters": weak, "weak_vif_threshold": float(weak_vif),
            "note": "normalised Fisher-information collinearity diagnostic of the stage-1 (80-step) "
                    "objective's data terms (without the link-length prior) at the returned "
                    "parameters; not a confidence interval"}


def _objective(trajs: list[Trajectory], length: int, cfg: FitConfig, velocity_scale: float,
               rest: float, weighting: str = "sample", max_substep_s: float | None = None,
               free_anchors: bool = False) -> tuple[WindowSet, Objective]:
    ws = build_windows(trajs, length, cfg.min_tail_steps, rest,
                       cfg.max_substep_s if max_substep_s is None else max_substep_s, weighting)
    return ws, Objective(ws, math.radians(cfg.angle_scale_deg), velocity_scale, free_anchors,
                         cfg.anchor_iterations, prior=cfg.link1_prior())


def window_objective(trajs: list[Trajectory], cfg: FitConfig) -> Objective:
    """The stage-1 objective ``fit`` minimises for ``trajs`` (its cost, per-trajectory MSE and
    Gauss-Newton terms at any parameter vector)."""
    return _objective(trajs, cfg.window_steps, cfg, cfg.velocity_scale_rad_s, cfg.rest_velocity_rad_s,
                      free_anchors=cfg.free_anchors)[1]


def fit(trajs: list[Trajectory], init: BaseParams, cfg: FitConfig | None = None,
        progress: bool = True, extra_inits: list[BaseParams] | None = None) -> FitResult:
    """Fit all 12 parameters to ``trajs``; ``init`` sets the bounds and scales and is a start."""
    cfg = cfg or FitConfig()
    if not trajs:
        raise SysidError("fit: no training trajectories")
    t_start = time.perf_counter()
    scored = trajs                                   # training score: the validation metric as is
    trajs = [t.velocity_lag_corrected(cfg.velocity_lag_s) for t in trajs]
    _, _, compiled = step_functions()
    ws1, obj1 = _objective(trajs, cfg.window_steps, cfg, cfg.velocity_scale_rad_s,
                           cfg.rest_velocity_rad_s, free_anchors=cfg.free_anchors)
    obj2 = None
    if cfg.refine_window_steps > 0:
        _, obj2 = _objective(trajs, cfg.refine_window_steps, cfg, cfg.refine_velocity_scale_rad_s,
                             0.0, "sample" if cfg.refine_objective == "rmse" else cfg.refine_weighting,
                             cfg.refine_max_substep_s)
    p_init = init.to_vector()
    sc = np.maximum(np.abs(p_init), SCALE_FLOOR)
    lo, hi = param_bounds(p_init, cfg)
    cost_init = obj1.cost(np.clip(p_init, lo, hi))
    starts: list[tuple[str, np.ndarray]] = [("init", np.clip(p_init, lo, hi))]
    for k, extra in enumerate(extra_inits or []):
        starts.append((f"extra_init_{k}", np.clip(extra.to_vector(), lo, hi)))
    rng = np.random.default_rng(cfg.seed)
    for k in range(max(cfg.starts, 1) - 1):
        pert = p_init * np.exp(rng.normal(0.0, cfg.start_spread, NP))
        starts.append((f"random_{k}", np.clip(pert, lo, hi)))
    history: list[dict[str, Any]] = []
    cands: list[dict[str, Any]] = []
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(starts) * (1 + (len(cfg.refine_solvers) if obj2 else 0)), desc="fit",
                   unit="stage")
    for name, p0 in starts:
        obj1.reset_anchors()
        p1, solver, status, iters, c1 = _minimise(obj1, p0, sc, lo, hi, cfg.max_iter, cfg)
        rec: dict[str, Any] = {"start": name, "stage": 1, "window_steps": cfg.window_steps,
                               "solver": solver, "status": status, "iterations": iters, "cost": c1}
        if _valid(p1):
            rec["train_rollout_score_deg"], per = training_score(scored, p1)
            cands.append({**rec, "p": p1, "per": per, "stage1_cost": c1})
        else:
            rec["status"] += " (invalid parameters)"
        history.append(rec)
        if bar is not None:
            bar.update(1)
        for rs in (cfg.refine_solvers if obj2 is not None and _valid(p1) else ()):
            assert obj2 is not None
            p2, solver2, st2, it2, c2 = _refine(obj2, p1, sc, lo, hi, replace(cfg, solver=rs))
            rec2: dict[str, Any] = {"start": name, "stage": 2, "window_steps": cfg.refine_window_steps,
                                    "objective": cfg.refine_objective, "solver": solver2,
                                    "status": st2, "iterations": it2, "cost_stage2": c2}
            if _valid(p2):
                rec2["cost"] = obj1.cost(p2)
                rec2["train_rollout_score_deg"], per2 = training_score(scored, p2)
                cands.append({**rec2, "p": p2, "per": per2, "stage1_cost": rec2["cost"],
                              "solver": f"{solver} / {solver2} (stage 2)", "iterations": iters + it2,
                              "status": f"stage 1: {status}; stage 2: {st2}"})
            else:
                rec2["status"] += " (invalid parameters)"
            history.append(rec2)
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    if not cands:
        raise SysidError(f"fit: no start produced valid parameters: {history}")
    key = "train_rollout_score_deg" if cfg.select == "train_rollout" else "stage1_cost"
    best = min(cands, key=lambda c: c[key])
    p_hat = best["p"]
    _, _, jtj = obj1.gauss_newton(p_hat, prior=False)          # what the data alone determine
    rel = np.maximum(np.abs(p_hat), SCALE_FLOOR)
    fisher = fisher_summary(jtj * np.outer(rel, rel), cfg.weak_vif)
    elapsed = time.perf_counter() - t_start
    selected = {"start": best["start"], "stage": best["stage"], "criterion": cfg.select,
                "train_rollout_score_deg": best["train_rollout_score_deg"],
                "n_candidates": len(cands), "compiled": compiled,
                "rule": ("lowest mean full-rollout angle RMSE over the training trajectories and "
                         "both joints" if cfg.select == "train_rollout"
                         else "lowest stage-1 (80-step) cost") + "; validation data not used"}
    return FitResult(params=BaseParams.from_vector(p_hat), cost=float(obj1.cost(p_hat)),
                     cost_init=cost_init, solver=best["solver"], status=best["status"],
                     iterations=int(best["iterations"]), fit_time_s=elapsed,
                     n_transitions=ws1.n_transitions, counts=ws1.counts, fisher=fisher,
                     history=history, selected=selected, train_rollout_rmse_deg=best["per"])
