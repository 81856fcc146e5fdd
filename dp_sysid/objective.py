"""Simulation-error objective of the identification: windows, RK4 sensitivities, cost and GN terms.

A window starts at a measured state and is simulated with the measured torques and step
lengths (``dp_model.rk4_expr``). The residuals are the wrapped angle and the velocity errors
after every measured step, divided by the residual scales and by sqrt(number of transitions).

A measured step longer than ``max_substep_s`` is split into equal RK4 substeps with the same
torque; only the state at the end of the measured step enters the residuals. This keeps RK4
stable where the smoothed Coulomb term is stiff (d tau_f / d dq2 = c_f2 / eps, about 1000 1/s
at the elbow: RK4 is unstable for h > 2.8 ms there) and makes the cost a smooth function of
the parameters, so IPOPT converges; with ``max_substep_s = 0`` every measured step is one RK4
step (the validation metric).

The per-step work is one CasADi SX function (RK4 step plus forward sensitivities d x / d p)
compiled with the system C compiler when one is available (built once into the on-disk cache
``dp_model.compile_cache``), looped over each window with ``mapaccum`` and over windows with
``map``: no Python in the inner loops. Windows are grouped into batches of equal padded length
(padding steps have h = 0 and weight 0).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from functools import cache
from typing import Any

import casadi as ca
import numpy as np

from dp_model import NP, NX, compile_cache, rk4_expr, wrap_angle
from dp_model.dynamics import BufferedFunction

from .trajectory import SysidError, Trajectory

#: Rows of the per-step data matrix: tau1, tau2, h, y (4: measured state after the step) and
#: w (4: residual weights of q1, q2, dq1, dq2; 0 at substeps that do not end a measured step).
ND = 11
#: Inputs of the window functions: initial states, data, parameters, residual scale.
_IN = ["x0", "data", "p", "scale"]
#: Padded window lengths are rounded up to a multiple of this (fewer distinct batch shapes).
PAD_QUANTUM = 32


@dataclass
class Batch:
    """Windows of one padded length: x0 (4, nw) initial measured states; data (11, nw L) per
    compute step [tau1, tau2, h, y1..y4, w1..w4] (w > 0, the residual weights, where a measured
    transition ends; 0 at substeps and padding); names: the trajectory of each window."""

    length: int
    x0: np.ndarray
    data: np.ndarray
    names: list[str]

    @property
    def n_windows(self) -> int:
        return int(self.x0.shape[1])


@dataclass
class WindowSet:
    """All windows of a fit, in batches, with the per-trajectory counts for the provenance."""

    window_steps: int
    batches: list[Batch]
    counts: list[dict[str, Any]]
    n_transitions: int
    n_compute_steps: int

    @property
    def n_windows(self) -> int:
        return sum(b.n_windows for b in self.batches)


def substeps_for(dt: np.ndarray, max_substep_s: float) -> np.ndarray:
    """RK4 substeps per measured step: ceil(dt / max_substep_s), at least 1 (1 if max is 0)."""
    if max_substep_s <= 0:
        return np.ones(dt.shape, dtype=int)
    return np.maximum(1, np.ceil(dt / max_substep_s - 1e-9).astype(int))


def build_windows(trajs: list[Trajectory], window_steps: int, min_tail: int = 10,
                  rest_velocity: float = 0.0, max_substep_s: float = 0.0,
                  weighting: str = "sample") -> WindowSet:
    """Cut trajectories into consecutive windows of ``window_steps`` measured steps.

    ``window_steps`` at least as long as a trajectory gives one window per trajectory (its
    full open-loop rollout). A last partial window is kept if it has ``min_tail`` steps.
    Windows in which the measured shoulder speed stays below ``rest_velocity`` rad/s (the
    pendulum hanging at rest: no information but static friction, which the model does not
    have) are skipped and counted as ``at_rest_windows``.

    ``weighting``: ``sample`` weights every fitted transition alike; ``trajectory`` weights
    each trajectory alike (the cost becomes the mean over trajectories of their mean squared
    error, like the per-trajectory rollout RMSE of the validation).
    """
    if weighting not in ("sample", "trajectory"):
        raise SysidError(f"fit: weighting {weighting!r}, expected sample or trajectory")
    if window_steps < 1:
        raise SysidError(f"fit: window length must be >= 1 step, got {window_steps}")
    wins: list[tuple[np.ndarray, np.ndarray]] = []
    counts = []
    for tr in trajs:
        n = tr.n_transitions
        if n < max(min(window_steps, min_tail), 1):
            raise SysidError(f"{tr.meta.get('source', tr.name)}: trajectory '{tr.name}' has {n} "
                             f"transitions, too short for one window (window_steps {window_steps}, "
                             f"min_tail_steps {min_tail})")
        xs, dt = tr.x, tr.dt
        nsub = substeps_for(dt, max_substep_s)
        used = nwin = rest = 0
        for s in range(0, n, window_steps):
            m = min(window_steps, n - s)
            if m < min(window_steps, min_tail):
                break
            if rest_velocity > 0 and np.abs(xs[s:s + m + 1, 2]).max() < rest_velocity:
                rest += 1
                continue
            k = np.repeat(np.arange(s, s + m), nsub[s:s + m])          # measured step per compute step
            last = np.r_[k[1:] != k[:-1], True]                        # compute step ends its step
            d = np.empty((ND, k.size))
            d[0:2] = tr.tau[k].T
            d[2] = dt[k] / nsub[k]
            d[3:7] = xs[k + 1].T
            d[7:11] = last.astype(float)
            wins.append((xs[s].copy(), d, tr.name))
            used += m
            nwin += 1
        counts.append({"bag": tr.name, "transitions": n, "used": used, "windows": nwin,
                       "at_rest_windows": rest, "aborted": tr.aborted,
                       "substeps_max": int(nsub.max()) if nsub.size else 1})
    if not wins:
        raise SysidError("fit: no window left to fit (all at rest?)")
    if weighting == "trajectory":                                      # w^2 = n / (n_traj T)
        used = {c["bag"]: c["used"] for c in counts}
        n_all, n_tr = sum(used.values()), sum(1 for v in used.values() if v > 0)
        wins = [(x0, np.vstack([d[:7], d[7:] * math.sqrt(n_all / (used[nm] * n_tr))]), nm)
                for x0, d, nm in wins]
    groups: dict[int, list[tuple[np.ndarray, np.ndarray, str]]] = {}
    for x0, d, nm in wins:
        L = int(math.ceil(d.shape[1] / PAD_QUANTUM) * PAD_QUANTUM)
        groups.setdefault(L, []).append((x0, d, nm))
    batches = []
    for L in sorted(groups):
        x0s, ds, names = [], [], []
        for x0, d, nm in groups[L]:
            pad = np.zeros((ND, L - d.shape[1]))
            pad[3:7] = d[3:7, -1:]                                     # h = 0, w = 0: identity steps
            x0s.append(x0)
            ds.append(np.hstack([d, pad]))
            names.append(nm)
        batches.append(Batch(L, np.array(x0s).T, np.hstack(ds), names))
    n_tr = int(sum(c["used"] for c in counts))
    n_cs = int(sum(b.data.shape[1] for b in batches))
    return WindowSet(window_steps, batches, counts, n_tr, n_cs)


#: Compiler flags of the fit's step functions (CasADi's shell JIT compiled them with -O2).
COMPILE_FLAGS = ("-O2", "-fPIC", "-shared")
#: Code-generation options: those of CasADi's JIT, so the generated C is the same as its.
CODEGEN_OPTIONS = {"prefix": "jit"}


def _step_syms() -> tuple[Any, ...]:
    x = ca.SX.sym("x", NX)
    d = ca.SX.sym("d", ND)
    p = ca.SX.sym("p", NP)
    s = ca.SX.sym("s", NX)
    xn = rk4_expr(x, d[0:2], d[2], p)
    e = xn - d[3:7]
    r = ca.vertcat(wrap_angle(e[0]), wrap_angle(e[1]), e[2], e[3]) * s * d[7:11]
    return x, d, p, s, xn, r


def _functions(*specs: tuple[str, list[Any], list[Any]]) -> tuple[list[ca.Function], bool]:
    """CasADi Functions (name, inputs, outputs), compiled with the system C compiler into the
    on-disk cache (``dp_model.compile_cache``; one library per function, built once for all
    processes and runs) when one works, else the virtual machine with a warning; returns them
    and whether compiled."""
    fns = [ca.Function(n, i, o) for n, i, o in specs]
    try:
        return [compile_cache.compiled_functions([f], COMPILE_FLAGS, f.name(), CODEGEN_OPTIONS)[0]
                for f in fns], True
    except compile_cache.CompileError as e:
        warnings.warn(f"dp_sysid: C compilation of the fit functions failed ({e}); "
                      "using the CasADi virtual machine (slower)", stacklevel=3)
    return fns, False


@cache
def anchor_step_function() -> ca.Function:
    """anchor: (x, S0, d, p, s) -> (x+, S0+, r, J0) with S0 = dx/dx0 (4, 4), J0 = dr/dx0 (4, 4):
    the sensitivities of a window's residuals to its initial state (``Objective.fit_anchors``)."""
    x, d, p, s, xn, r = _step_syms()
    S0 = ca.SX.sym("S0", NX, NX)
    (fa,), _ = _functions(("sysid_anchor_step", [x, S0, d, p, s],
                           [xn, ca.jacobian(xn, x) @ S0, r, ca.jacobian(r, x) @ S0]))
    return fa


@cache
def step_functions() -> tuple[ca.Function, ca.Function, bool]:
    """(cost step, sensitivity step, compiled?).

    cost: (x, c, d, p, s) -> (x+, c + |r|^2); sens: (x, S, d, p, s) -> (x+, S+, r, J) with
    S = dx/dp (4, 12), J = dr/dp (4, 12).
    """
    x, d, p, s, xn, r = _step_syms()
    c = ca.SX.sym("c")
    S = ca.SX.sym("S", NX, NP)
    Sn = ca.jacobian(xn, x) @ S + ca.jacobian(xn, p)
    J = ca.jacobian(r, x) @ S + ca.jacobian(r, p)
    (fc, fs), compiled = _functions(("sysid_cost_step", [x, c, d, p, s], [xn, c + ca.sumsqr(r)]),
                                    ("sysid_sens_step", [x, S, d, p, s], [xn, Sn, r, J]))
    return fc, fs, compiled


def build_step_functions() -> bool:
    """Build (compile, or load from the disk cache) the fit's step functions now; True if
    compiled.  They are kept per process; the first fit otherwise pays the loading (or, on a
    cold cache, the compilation), time a controller identifying its cell online does not have
    (``dp_nmpc.adapt``)."""
    anchor_step_function()
    return step_functions()[2]


class _BatchEval:
    """The cost and sensitivity functions of one batch, called on preallocated NumPy buffers."""

    def __init__(self, b: Batch) -> None:
        fc, fs, _ = step_functions()
        L, nw = b.length, b.n_windows
        x0 = ca.MX.sym("x0", NX)
        d = ca.MX.sym("d", ND, L)
        p = ca.MX.sym("p", NP)
        s = ca.MX.sym("s", NX)
        pr, sr = ca.repmat(p, 1, L), ca.repmat(s, 1, L)
        _, c = fc.mapaccum("sysid_cost_acc", L, [0, 1], [0, 1])(x0, 0, d, pr, sr)
        _, _, r, J = fs.mapaccum("sysid_sens_acc", L, [0, 1], [0, 1])(x0, ca.MX.zeros(NX, NP), d, pr, sr)
        wc = ca.Function("sysid_cost_win", [x0, d, p, s], [c[:, -1]], _IN, ["cost"])
        ws = ca.Function("sysid_sens_win", [x0, d, p, s], [r, J], _IN, ["r", "J"])
        self.cost_fn = BufferedFunction(wc.map("sysid_cost_wins", "serial", nw, [2, 3], []))
        self.sens_fn = BufferedFunction(ws.map("sysid_sens_wins", "serial", nw, [2, 3], []))
        self._anchor: BufferedFunction | None = None
        self.batch = b
        self.set_data(b.data)

    def set_data(self, data: np.ndarray) -> None:
        self.data = data
        for f in (self.cost_fn, self.sens_fn, self._anchor):
            if f is not None:
                f.input("x0")[...] = self.batch.x0.ravel(order="F")
                f.input("data")[...] = data.ravel(order="F")
        self.keep = np.any(data[7:11] > 0, axis=0)

    def set_x0(self, x0: np.ndarray) -> None:
        self.batch.x0[...] = x0
        for f in (self.cost_fn, self.sens_fn, self._anchor):
            if f is not None:
                f.input("x0")[...] = x0.ravel(order="F")

    def anchor_sens(self, p: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(r (nw, L, 4), J0 (nw, L, 4, 4)): every compute step's residuals (0 where not kept) and
        their derivatives by the window's initial state, J0[w, j, i, k] = d r_i / d x0_k."""
        if self._anchor is None:
            fa = anchor_step_function()
            L, nw = self.batch.length, self.batch.n_windows
            x0 = ca.MX.sym("x0", NX)
            d = ca.MX.sym("d", ND, L)
            p_ = ca.MX.sym("p", NP)
            s_ = ca.MX.sym("s", NX)
            _, _, r, J = fa.mapaccum("sysid_anchor_acc", L, [0, 1], [0, 1])(
                x0, ca.MX.eye(NX), d, ca.repmat(p_, 1, L), ca.repmat(s_, 1, L))
            wa = ca.Function("sysid_anchor_win", [x0, d, p_, s_], [r, J], _IN, ["r", "J0"])
            self._anchor = BufferedFunction(wa.map("sysid_anchor_wins", "serial", nw, [2, 3], []))
            self.set_data(self.data)
        f = self._anchor
        f.input("p")[...] = p
        f.input("scale")[...] = s
        f()
        L, nw = self.batch.length, self.batch.n_windows
        r = f.output("r").reshape(nw, L, NX)                       # column-major (4, nw L)
        J = f.output("J0").reshape(nw, L, NX, NX).transpose(0, 1, 3, 2)  # (4, 4 nw L) -> [w, j, i, k]
        return r, J

    def window_costs(self, p: np.ndarray, s: np.ndarray) -> np.ndarray:
        """(nw,) sum of squared residuals of each window."""
        f = self.cost_fn
        f.input("p")[...] = p
        f.input("scale")[...] = s
        f()
        return f.output("cost").reshape(-1)

    def cost(self, p: np.ndarray, s: np.ndarray) -> float:
        return float(self.window_costs(p, s).sum())

    def sens(self, p: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(r (m, 4), A (m, 12, 4)) at the kept steps: A[j, k, i] = d r_i(step j) / d p_k."""
        f = self.sens_fn
        f.input("p")[...] = p
        f.input("scale")[...] = s
        f()
        r = f.output("r").reshape(-1, NX)[self.keep]
        A = f.output("J").reshape(-1, NP, NX)[self.keep]
        return r, A


def _solve_blocks(H: np.ndarray, b: np.ndarray) -> np.ndarray:
    """H[w]^-1 b[w] for (nw, 4, 4) symmetric H and (nw, 4) or (nw, 4, m) b.  A block that is not
    finite (a trial point whose rollout diverged) or not positive definite gives 0 (no step)."""
    vec = b.ndim == 2
    bb = b[..., None] if vec else b
    out = np.zeros(bb.shape)
    ok = np.isfinite(H).all(axis=(1, 2)) & np.isfinite(bb).all(axis=(1, 2))
    for w in np.flatnonzero(ok):
        try:
            c = np.linalg.cholesky(H[w] + 1e-12 * np.trace(H[w]) * np.eye(NX))
        except np.linalg.LinAlgError:
            continue
        out[w] = np.linalg.solve(c.T, np.linalg.solve(c, bb[w]))
    return out[..., 0] if vec else out


#: Gravitational acceleration (m/s^2) inside P4, P5 (the link-1 length prior's l1 = g P2 / P5).
GRAVITY_M_S2 = 9.81


def link1_length_m(p: np.ndarray) -> float:
    """Shoulder-to-elbow axis distance implied by base parameters: l1 = g P2 / P5.

    P2 = l1 (m2 r2) and P5 = g (m2 r2) hold for any mass distribution of link 2 whose centre of
    mass lies on the link's axis (the base-parameter model's assumption), so their ratio is
    geometry alone.
    """
    return GRAVITY_M_S2 * float(p[1]) / float(p[4])


@dataclass(frozen=True)
class LinkLengthPrior:
    """Gaussian prior on the link-1 length: one residual (g P2 / P5 - length_m) / sd_m."""

    length_m: float
    sd_m: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.length_m) and self.length_m > 0):
            raise SysidError(f"fit config: field 'link1_length_m' must be > 0, got {self.length_m}")
        if not (math.isfinite(self.sd_m) and self.sd_m > 0):
            raise SysidError(f"fit config: field 'link1_length_sd_m' must be > 0, got {self.sd_m}")

    def __str__(self) -> str:
        return f"{1e3 * self.length_m:.2f} +- {1e3 * self.sd_m:.2f} mm"

    def residual(self, p: np.ndarray) -> tuple[float, np.ndarray]:
        """(r, dr/dp (12,))."""
        g, p2, p5 = GRAVITY_M_S2, float(p[1]), float(p[4])
        r = (link1_length_m(p) - self.length_m) / self.sd_m
        jac = np.zeros(NP)
        jac[1] = g / (p5 * self.sd_m)
        jac[4] = -g * p2 / (p5 * p5 * self.sd_m)
        return r, jac


class Objective:
    """0.5 |r(p)|^2 of a WindowSet; residuals scaled by 1/scale and 1/sqrt(n_transitions).

    ``velocity_scale = inf`` drops the velocity residuals (angles only, like the rollout RMSE).

    ``prior``: a ``LinkLengthPrior`` adds its residual (the link-1 length, from the drawing, in
    standard deviations) to the cost, the gradient, the Gauss-Newton Hessian and the residual
    vector; ``trajectory_mse`` and the data-only terms (``gauss_newton(..., prior=False)``)
    leave it out.

    ``free_anchors``: each window's initial state is estimated too, not taken as measured.  The
    spec's windows start at the measured state; a velocity sensor with 0.05-0.1 rad/s noise then
    starts every window off by that much, and the fitted parameters absorb the resulting drift
    (errors in variables).  With free anchors the measured initial state is one more residual of
    its window (the same scales) and the cost is minimised over the 4 initial-state values of
    every window at each parameter vector (variable projection: ``cost``, ``gauss_newton`` and
    ``residual_jacobian`` are those of the reduced problem, the Gauss-Newton Hessian the Schur
    complement of the anchor block).  The anchors are warm-started from the last evaluation.
    """

    def __init__(self, ws: WindowSet, angle_scale_rad: float, velocity_scale: float,
                 free_anchors: bool = False, anchor_iterations: int = 2,
                 prior: LinkLengthPrior | None = None) -> None:
        self.ws = ws
        self.prior = prior
        vs = 0.0 if math.isinf(velocity_scale) else 1.0 / velocity_scale
        self.s = np.array([1 / angle_scale_rad, 1 / angle_scale_rad, vs, vs]) / math.sqrt(
            max(ws.n_transitions, 1))
        self._evals = [_BatchEval(b) for b in ws.batches]
        self._x0_measured = [b.x0.copy() for b in ws.batches]
        self.free_anchors = bool(free_anchors)
        self.anchor_iterations = int(anchor_iterations)
        self.n_cost = 0
        self.n_jac = 0

    def reweight(self, factors: dict[str, np.ndarray]) -> None:
        """Multiply the residual weights of each trajectory's windows by ``factors[name]`` (4,)."""
        for e in self._evals:
            b = e.batch
            data = b.data.copy()
            f = np.array([np.asarray(factors.get(nm, np.ones(NX)), dtype=float) for nm in b.names])
            data[7:11] *= np.repeat(f.T, b.length, axis=1)
            e.set_data(data)

    # ------------------------------------------------------------------ free anchors

    def _prior(self, k: int) -> np.ndarray:
        """(nw, 4) scaled anchor residuals s * (x0 - measured x0) of batch k (angles wrapped)."""
        e0 = self._evals[k].batch.x0 - self._x0_measured[k]
        e0[:2] = wrap_angle(e0[:2])
        return (self.s[:, None] * e0).T

    def _window_costs(self, k: int, p: np.ndarray) -> np.ndarray:
        """(nw,) squared residuals of batch k's windows, anchor residuals included."""
        return self._evals[k].window_costs(p, self.s) + np.sum(self._prior(k) ** 2, axis=1)

    def fit_anchors(self, p: np.ndarray, iterations: int | None = None, tol: float = 1e-5) -> float:
        """Gauss-Newton on every window's initial state with the parameters ``p`` fixed (a step
        that raises its window's cost is halved, then dropped), until the largest step is below
        ``tol`` (rad, rad/s) or after ``iterations``.  Returns the largest accepted x0 change of
        the last iteration."""
        p = np.asarray(p, dtype=float)
        step = 0.0
        for k, e in enumerate(self._evals):
            c_cur = self._window_costs(k, p)
            for _ in range(self.anchor_iterations if iterations is None else max(int(iterations), 0)):
                r, J = e.anchor_sens(p, self.s)
                g = np.einsum("wjik,wji->wk", J, r) + self.s[None, :] * self._prior(k)
                H = np.einsum("wjik,wjil->wkl", J, J) + np.diag(self.s ** 2)[None]
                dx = -_solve_blocks(H, g)                                   # (nw, 4)
                if float(np.abs(dx).max(initial=0.0)) < tol:
                    break
                x0 = e.batch.x0.copy()
                accepted = np.zeros(len(dx), dtype=bool)
                for frac in (1.0, 0.5):
                    e.set_x0(np.where(accepted[None, :], e.batch.x0, x0 + frac * dx.T))
                    c_new = self._window_costs(k, p)
                    ok = ~accepted & np.isfinite(c_new) & (c_new <= c_cur)
                    c_cur = np.where(ok, c_new, c_cur)
                    accepted |= ok
                    e.set_x0(np.where(accepted[None, :], e.batch.x0, x0))
                    if accepted.all():
                        break
                moved = float(np.abs(e.batch.x0 - x0).max(initial=0.0))
                step = max(step, moved)
                if moved < tol:
                    break
        return step

    def reset_anchors(self) -> None:
        """Windows start at the measured states again."""
        for e, y0 in zip(self._evals, self._x0_measured, strict=True):
            e.set_x0(y0.copy())

    def _reduced(self, p: np.ndarray) -> list[tuple[np.ndarray, ...]]:
        """Per batch: (r (m, 4), A (m, 12, 4), J0 (m, 4, 4), window of each row (m,),
        prior r0 (nw, 4), H0p (nw, 4, 12), M (nw, 4, 12) = H00^-1 H0p): the blocks of the
        anchor-eliminated Gauss-Newton problem."""
        out = []
        for k, e in enumerate(self._evals):
            r, A = e.sens(p, self.s)
            _, J0 = e.anchor_sens(p, self.s)
            nw, L = e.batch.n_windows, e.batch.length
            J0 = J0.reshape(nw * L, NX, NX)[e.keep]
            win = np.flatnonzero(e.keep) // L
            H00 = np.zeros((nw, NX, NX))
            np.add.at(H00, win, np.einsum("jik,jil->jkl", J0, J0))
            H00 += np.diag(self.s ** 2)[None]
            H0p = np.zeros((nw, NX, NP))
            np.add.at(H0p, win, np.einsum("jik,jpi->jkp", J0, A))
            out.append((r, A, J0, win, self._prior(k), H0p, _solve_blocks(H00, H0p)))
        return out

    # ------------------------------------------------------------------ cost and GN terms

    def trajectory_mse(self, p: np.ndarray) -> dict[str, np.ndarray]:
        """Unweighted mean squared residuals (4,) per trajectory (angles in rad^2)."""
        if self.free_anchors:
            self.fit_anchors(p)
        out: dict[str, list[np.ndarray]] = {}
        for e in self._evals:
            b = e.batch
            e.set_data(b.data)
            r, _ = e.sens(np.asarray(p, dtype=float), np.ones(NX))
            keep = np.flatnonzero(e.keep)
            win = keep // b.length
            for k, nm in enumerate(b.names):
                rk = r[win == k]
                out.setdefault(nm, []).append(rk)
        return {nm: np.mean(np.vstack(v) ** 2, axis=0) for nm, v in out.items()}

    def _prior_cost(self, p: np.ndarray) -> float:
        return 0.5 * self.prior.residual(p)[0] ** 2 if self.prior is not None else 0.0

    def cost(self, p: np.ndarray) -> float:
        self.n_cost += 1
        p = np.asarray(p, dtype=float)
        if self.free_anchors:
            self.fit_anchors(p)
            return 0.5 * float(sum(self._window_costs(k, p).sum() for k in range(len(self._evals)))) \
                + self._prior_cost(p)
        return 0.5 * sum(e.cost(p, self.s) for e in self._evals) + self._prior_cost(p)

    def _sens(self, p: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        self.n_jac += 1
        p = np.asarray(p, dtype=float)
        return [e.sens(p, self.s) for e in self._evals]

    def residual_jacobian(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(r (m,), J (m, 12)) over the compute steps that end a measured step (with free
        anchors: plus the anchor residuals, and J the anchor-projected Jacobian)."""
        p = np.asarray(p, dtype=float)
        rs, Js = [], []
        if not self.free_anchors:
            for r, A in self._sens(p):
                rs.append(r.reshape(-1))
                Js.append(A.transpose(0, 2, 1).reshape(-1, NP))
        else:
            self.fit_anchors(p)
            self.n_jac += 1
            for r, A, J0, win, r0, _, M in self._reduced(p):
                rs += [r.reshape(-1), r0.reshape(-1)]
                Js += [(A.transpose(0, 2, 1) - np.einsum("jik,jkp->jip", J0, M[win])).reshape(-1, NP),
                       (-self.s[None, :, None] * M).reshape(-1, NP)]
        if self.prior is not None:
            r_p, j_p = self.prior.residual(p)
            rs.append(np.array([r_p]))
            Js.append(j_p[None, :])
        return np.concatenate(rs), np.vstack(Js)

    def gauss_newton(self, p: np.ndarray, prior: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
        """(cost, gradient J^T r (12,), Gauss-Newton Hessian J^T J (12, 12)); ``prior=False``:
        the data terms alone (without the link-length prior)."""
        p = np.asarray(p, dtype=float)
        cost, g, H = self._data_gauss_newton(p)
        if prior and self.prior is not None:
            r_p, j_p = self.prior.residual(p)
            cost, g, H = cost + 0.5 * r_p * r_p, g + r_p * j_p, H + np.outer(j_p, j_p)
        return cost, g, H

    def _data_gauss_newton(self, p: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        cost, g, H = 0.0, np.zeros(NP), np.zeros((NP, NP))
        if not self.free_anchors:
            for r, A in self._sens(p):
                cost += 0.5 * float(np.sum(r * r))
                g += np.einsum("jki,ji->k", A, r)
                H += np.tensordot(A, A, axes=([0, 2], [0, 2]))
            return cost, g, H
        self.fit_anchors(p)
        self.n_jac += 1
        for r, A, J0, win, r0, H0p, M in self._reduced(p):
            cost += 0.5 * float(np.sum(r * r) + np.sum(r0 * r0))
            # Reduced problem: g = gp - H0p^T H00^-1 g0, H = Hpp - H0p^T H00^-1 H0p.
            g0 = np.zeros((len(M), NX))
            np.add.at(g0, win, np.einsum("jik,ji->jk", J0, r))
            g0 += self.s[None, :] * r0
            g += np.einsum("jki,ji->k", A, r) - np.einsum("wkp,wk->p", M, g0)
            H += np.tensordot(A, A, axes=([0, 2], [0, 2])) - np.einsum("wkp,wkq->pq", H0p, M)
        return cost, g, H


__all__ = ["Batch", "GRAVITY_M_S2", "LinkLengthPrior", "Objective", "WindowSet", "build_windows",
           "link1_length_m", "step_functions", "substeps_for"]
