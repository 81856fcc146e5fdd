"""The spec's identification: re-anchored RK4 simulation-error minimisation over measured steps.

Each trajectory is cut into windows of ``window_steps`` measured steps. Every window starts at
the measured state, is simulated with the measured step lengths and torques (one RK4 step per
measured step, ``dp_model.rk4_expr``), and its wrapped angle and velocity errors, divided by
the residual scales, are the least-squares residuals. All 12 parameters are fitted with IPOPT
(Gauss-Newton Hessian, bounds, parameter scaling, mass-matrix positivity) and, when IPOPT
fails, scipy ``least_squares(method='trf')``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from functools import cache
from typing import Any

import casadi as ca
import numpy as np
from scipy.optimize import least_squares

from dp_model import NP, NX, PARAM_NAMES, BaseParams, ParamsError, rk4_expr

from .config import FitConfig
from .trajectory import SysidError, Trajectory

#: Floors of the parameter scales (SI units, PARAM_NAMES order) for values near zero.
SCALE_FLOOR = np.array([1e-5, 1e-5, 1e-5, 1e-3, 1e-3, 1e-5, 1e-5, 1e-5, 1e-4, 1e-4, 1e-7, 1e-7])


@dataclass
class Windows:
    """Windows stacked column-wise: x0 (4, nw); tau (2, nw L); h (1, nw L) s; y (4, nw L) measured
    state after each step; w (1, nw L) 1 for real steps, 0 for padding of short tail windows."""

    length: int
    x0: np.ndarray
    tau: np.ndarray
    h: np.ndarray
    y: np.ndarray
    w: np.ndarray
    counts: list[dict[str, Any]]

    @property
    def n_windows(self) -> int:
        return int(self.x0.shape[1])

    @property
    def n_transitions(self) -> int:
        return int(self.w.sum())


def make_windows(trajs: list[Trajectory], length: int, min_tail: int = 10,
                 rest_velocity: float = 0.0) -> Windows:
    """Cut trajectories into consecutive windows of ``length`` steps (short tails padded).

    Windows in which the measured shoulder speed stays below ``rest_velocity`` rad/s (the
    pendulum at rest, elbow Coulomb friction stiff) are skipped and counted as ``at_rest``.
    """
    x0, tau, h, y, w, counts = [], [], [], [], [], []
    for tr in trajs:
        if tr.n_transitions < min(length, min_tail):
            raise SysidError(f"{tr.meta.get('source', tr.name)}: trajectory '{tr.name}' has "
                             f"{tr.n_transitions} transitions, too short for one window "
                             f"(window_steps {length}, min_tail_steps {min_tail})")
        xs, dt, n = tr.x, tr.dt, tr.n_transitions
        used = nwin = rest = 0
        for s in range(0, n, length):
            m = min(length, n - s)
            if m < min(length, min_tail):
                break
            if rest_velocity > 0 and np.abs(xs[s:s + m + 1, 2]).max() < rest_velocity:
                rest += 1
                continue
            tw = np.zeros((2, length))
            hw = np.zeros((1, length))
            yw = np.repeat(xs[s + m][:, None], length, axis=1)
            ww = np.zeros((1, length))
            tw[:, :m] = tr.tau[s:s + m].T
            hw[0, :m] = dt[s:s + m]
            yw[:, :m] = xs[s + 1:s + 1 + m].T
            ww[0, :m] = 1.0
            x0.append(xs[s])
            tau.append(tw)
            h.append(hw)
            y.append(yw)
            w.append(ww)
            used += m
            nwin += 1
        counts.append({"bag": tr.name, "transitions": n, "used": used, "windows": nwin,
                       "at_rest_windows": rest, "aborted": tr.aborted})
    return Windows(length, np.array(x0).T, np.hstack(tau), np.hstack(h), np.hstack(y),
                   np.hstack(w), counts)


def _wrap(e: Any) -> Any:
    return ca.atan2(ca.sin(e), ca.cos(e))


@cache
def window_functions(length: int, substeps: int = 1) -> tuple[ca.Function, ca.Function]:
    """SX functions of one window, inputs (x0, tau (2,L), h (1,L), y (4,L), w (1,L), p, s (4,)).

    ``win_r`` -> scaled residual (4, L); ``win_gn`` -> (residual (4, L), J^T J (12, 12),
    J^T r (12,), r^T r) with J the residual Jacobian in the parameters.
    """
    x0 = ca.SX.sym("x0", NX)
    tau = ca.SX.sym("tau", 2, length)
    h = ca.SX.sym("h", 1, length)
    y = ca.SX.sym("y", NX, length)
    w = ca.SX.sym("w", 1, length)
    p = ca.SX.sym("p", NP)
    s = ca.SX.sym("s", NX)
    x = x0
    cols = []
    for j in range(length):
        for _ in range(substeps):
            x = rk4_expr(x, tau[:, j], h[j] / substeps, p)
        e = x - y[:, j]
        cols.append(ca.vertcat(_wrap(e[0]), _wrap(e[1]), e[2], e[3]) * s * w[j])
    r = ca.horzcat(*cols)
    rv = ca.vec(r)
    jac = ca.jacobian(rv, p)
    ins = [x0, tau, h, y, w, p, s]
    names = ["x0", "tau", "h", "y", "w", "p", "s"]
    f_r = ca.Function("win_r", ins, [r], names, ["r"])
    f_gn = ca.Function("win_gn", ins, [r, ca.mtimes(jac.T, jac), ca.mtimes(jac.T, rv),
                                       ca.sumsqr(rv)], names, ["r", "JtJ", "Jtr", "rtr"])
    return f_r, f_gn


class WindowProblem:
    """Residuals of all windows as CasADi maps, cost 0.5 |r|^2 with r scaled by 1/sqrt(n)."""

    def __init__(self, win: Windows, angle_scale_rad: float, velocity_scale: float,
                 substeps: int = 1) -> None:
        self.win = win
        self.substeps = substeps
        f_r, f_gn = window_functions(win.length, substeps)
        nw = win.n_windows
        self.f_r = f_r.map("wins_r", "serial", nw, [5, 6], [])
        self.f_gn = f_gn.map("wins_gn", "serial", nw, [5, 6], [1, 2, 3])
        n = max(win.n_transitions, 1)
        self.s = np.array([1 / angle_scale_rad, 1 / angle_scale_rad,
                           1 / velocity_scale, 1 / velocity_scale]) / math.sqrt(n)
        self._data = [win.x0, win.tau, win.h, win.y, win.w]

    def residual(self, p: np.ndarray) -> np.ndarray:
        """Flat residual vector (4 nw L,)."""
        return np.asarray(self.f_r(*self._data, p, self.s)).ravel(order="F")

    def gauss_newton(self, p: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """(cost 0.5 r^T r, gradient J^T r (12,), J^T J (12, 12)) in the SI parameters."""
        _, jtj, jtr, rtr = self.f_gn(*self._data, p, self.s)
        return 0.5 * float(rtr), np.asarray(jtr).ravel(), np.asarray(jtj)

    def symbolic(self, p: Any) -> tuple[Any, Any]:
        """(r, J^T J) as MX expressions of a symbolic p (separate maps: f needs no Jacobian)."""
        r = self.f_r(*self._data, p, self.s)
        jtj = self.f_gn(*self._data, p, self.s)[1]
        return r, jtj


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


class MultiProblem:
    """Sum of several window problems (e.g. 80-step and 400-step windows), same interface."""

    def __init__(self, probs: list[WindowProblem]) -> None:
        self.probs = probs
        self.win = probs[0].win

    def residual(self, p: np.ndarray) -> np.ndarray:
        return np.concatenate([q.residual(p) for q in self.probs])

    def gauss_newton(self, p: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        outs = [q.gauss_newton(p) for q in self.probs]
        return (sum(o[0] for o in outs), sum(o[1] for o in outs), sum(o[2] for o in outs))

    def symbolic(self, p: Any) -> tuple[Any, Any]:
        outs = [q.symbolic(p) for q in self.probs]
        return ca.vertcat(*[ca.vec(o[0]) for o in outs]), sum(o[1] for o in outs[1:]) + outs[0][1]

    def jacobian(self, p: np.ndarray) -> np.ndarray:
        return np.vstack([_jacobian_map(q)(p) for q in self.probs])


def _solve_ipopt(prob: MultiProblem, p0: np.ndarray, sc: np.ndarray, lo: np.ndarray,
                 hi: np.ndarray, cfg: FitConfig) -> tuple[np.ndarray, str, int, bool]:
    th = ca.MX.sym("theta", NP)
    p = th * sc
    r, jtj = prob.symbolic(p)
    f = 0.5 * ca.sumsqr(r)
    g = _pd_constraints(p)
    lam_f = ca.MX.sym("lam_f")
    lam_g = ca.MX.sym("lam_g", g.shape[0])
    hess = lam_f * (ca.diag(sc) @ jtj @ ca.diag(sc))
    hess_lag = ca.Function("nlp_hess_l", [th, ca.MX.sym("p", 0), lam_f, lam_g], [ca.triu(hess)],
                           ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])
    opts = {"ipopt.print_level": int(cfg.print_level), "print_time": False,
            "ipopt.max_iter": int(cfg.max_iter), "ipopt.tol": float(cfg.tol),
            "ipopt.acceptable_tol": 1e-6, "ipopt.mu_strategy": "adaptive",
            "ipopt.nlp_scaling_method": "gradient-based", "hess_lag": hess_lag,
            "ipopt.sb": "yes"}
    solver = ca.nlpsol("sysid", "ipopt", {"x": th, "f": f, "g": g}, opts)
    sol = solver(x0=p0 / sc, lbx=lo / sc, ubx=hi / sc, lbg=1e-3, ubg=np.inf)
    st = solver.stats()
    ok = bool(st.get("success", False)) or st.get("return_status") in (
        "Solved_To_Acceptable_Level", "Maximum_Iterations_Exceeded")
    return (np.asarray(sol["x"]).ravel() * sc, str(st.get("return_status")),
            int(st.get("iter_count", 0)), ok)


def _solve_trf(prob: MultiProblem, p0: np.ndarray, sc: np.ndarray, lo: np.ndarray,
               hi: np.ndarray, cfg: FitConfig) -> tuple[np.ndarray, str, int, bool]:
    jfun = prob.jacobian

    def fun(th: np.ndarray) -> np.ndarray:
        return prob.residual(th * sc)

    def jac(th: np.ndarray) -> np.ndarray:
        return jfun(th * sc) * sc

    res = least_squares(fun, p0 / sc, jac=jac, bounds=(lo / sc, hi / sc), method="trf",
                        x_scale="jac", max_nfev=int(cfg.max_iter) * 2, ftol=1e-12, xtol=1e-10,
                        gtol=1e-10, verbose=1 if cfg.print_level else 0)
    return res.x * sc, f"trf: {res.message}", int(res.nfev), bool(res.success)


def _jacobian_map(prob: WindowProblem) -> Any:
    """Numeric residual Jacobian (m, 12) in the SI parameters."""
    L = prob.win.length
    x0 = ca.SX.sym("x0", NX)
    syms = [x0, ca.SX.sym("tau", 2, L), ca.SX.sym("h", 1, L), ca.SX.sym("y", NX, L),
            ca.SX.sym("w", 1, L), ca.SX.sym("p", NP), ca.SX.sym("s", NX)]
    f_r, _ = window_functions(L, prob.substeps)
    r = ca.vec(f_r(*syms))
    f_j = ca.Function("win_j", syms, [ca.jacobian(r, syms[5])]).map(
        "wins_j", "serial", prob.win.n_windows, [5, 6], [])
    m = NX * L

    def jac(p: np.ndarray) -> np.ndarray:
        j = np.asarray(f_j(*prob._data, p, prob.s))          # (4L, 12 nw)
        return j.reshape(m, NP, prob.win.n_windows, order="F").transpose(2, 0, 1).reshape(-1, NP)

    return jac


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
            "note": "normalised Fisher-information collinearity diagnostic; not a confidence interval"}


def fit(trajs: list[Trajectory], init: BaseParams, cfg: FitConfig | None = None,
        progress: bool = True) -> FitResult:
    """Fit all 12 parameters to ``trajs`` starting from ``init`` (e.g. the cell-203 values)."""
    cfg = cfg or FitConfig()
    if not trajs:
        raise SysidError("fit: no training trajectories")
    t_start = time.perf_counter()
    win = make_windows(trajs, cfg.window_steps, cfg.min_tail_steps, cfg.rest_velocity_rad_s)
    probs = [WindowProblem(win, math.radians(cfg.angle_scale_deg), cfg.velocity_scale_rad_s,
                           cfg.substeps)]
    for length in cfg.extra_window_steps:       # optional longer windows, same weight per step
        w2 = make_windows(trajs, int(length), cfg.min_tail_steps, cfg.rest_velocity_rad_s)
        probs.append(WindowProblem(w2, math.radians(cfg.angle_scale_deg),
                                   cfg.velocity_scale_rad_s, cfg.substeps))
    prob = MultiProblem(probs)
    p_init = init.to_vector()
    sc = np.maximum(np.abs(p_init), SCALE_FLOOR)
    lo, hi = param_bounds(p_init, cfg)
    cost_init = prob.gauss_newton(p_init)[0]
    rng = np.random.default_rng(cfg.seed)
    starts = [np.clip(p_init, lo, hi)]
    for _ in range(max(cfg.starts, 1) - 1):
        pert = p_init * np.exp(rng.normal(0.0, cfg.start_spread, NP))
        starts.append(np.clip(pert, lo, hi))
    history: list[dict[str, Any]] = []
    best: tuple[float, np.ndarray, str, str, int] | None = None
    iterator: Any = starts
    if progress and len(starts) > 1:
        from tqdm import tqdm
        iterator = tqdm(starts, desc="fit starts", unit="start")
    for k, p0 in enumerate(iterator):
        solver = cfg.solver
        if solver == "ipopt":
            p_hat, status, iters, ok = _solve_ipopt(prob, p0, sc, lo, hi, cfg)
            if not ok and cfg.fallback:
                history.append({"start": k, "solver": "ipopt", "status": status, "iterations": iters})
                solver = "trf"
                p_hat, status, iters, ok = _solve_trf(prob, p0, sc, lo, hi, cfg)
        else:
            p_hat, status, iters, ok = _solve_trf(prob, p0, sc, lo, hi, cfg)
        p_hat = np.minimum(np.maximum(p_hat, lo), hi)
        try:
            BaseParams.from_vector(p_hat)
        except ParamsError as e:
            history.append({"start": k, "solver": solver, "status": f"invalid: {e}"})
            continue
        cost = prob.gauss_newton(p_hat)[0]
        history.append({"start": k, "solver": solver, "status": status, "iterations": iters,
                        "cost": cost, "success": ok})
        if best is None or cost < best[0]:
            best = (cost, p_hat, solver, status, iters)
    if best is None:
        raise SysidError(f"fit: no start produced valid parameters: {history}")
    cost, p_hat, solver, status, iters = best
    if cfg.refine_window_steps > 0:               # stage 2: longer windows from the stage-1 fit
        w2 = make_windows(trajs, cfg.refine_window_steps, cfg.min_tail_steps, cfg.rest_velocity_rad_s)
        prob2 = MultiProblem([WindowProblem(w2, math.radians(cfg.angle_scale_deg),
                                            cfg.velocity_scale_rad_s, cfg.substeps)])
        p2, st2, it2, ok2 = _solve_ipopt(prob2, p_hat, sc, lo, hi, cfg)
        p2 = np.minimum(np.maximum(p2, lo), hi)
        try:
            BaseParams.from_vector(p2)
            valid2 = True
        except ParamsError:
            valid2 = False
        history.append({"stage": 2, "window_steps": cfg.refine_window_steps, "solver": "ipopt",
                        "status": st2, "iterations": it2, "success": ok2, "valid": valid2,
                        "cost_stage2": prob2.gauss_newton(p2)[0]})
        if valid2:
            p_hat, status, iters = p2, f"{status}; stage 2: {st2}", iters + it2
            cost = prob.gauss_newton(p_hat)[0]
    _, _, jtj = prob.gauss_newton(p_hat)
    rel = np.maximum(np.abs(p_hat), SCALE_FLOOR)
    fisher = fisher_summary(jtj * np.outer(rel, rel), cfg.weak_vif)
    elapsed = time.perf_counter() - t_start
    return FitResult(params=BaseParams.from_vector(p_hat), cost=cost, cost_init=cost_init,
                     solver=solver, status=status, iterations=iters, fit_time_s=elapsed,
                     n_transitions=win.n_transitions, counts=win.counts, fisher=fisher,
                     history=history)
