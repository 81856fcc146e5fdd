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
compiled with the system C compiler when one is available (``jit``), looped over each window
with ``mapaccum`` and over windows with ``map``: no Python in the inner loops. Windows are
grouped into batches of equal padded length (padding steps have h = 0 and weight 0).
"""

from __future__ import annotations

import math
import shutil
import warnings
from dataclasses import dataclass
from functools import cache
from typing import Any

import casadi as ca
import numpy as np

from dp_model import NP, NX, rk4_expr
from dp_model.dynamics import BufferedFunction

from .trajectory import SysidError, Trajectory

#: Rows of the per-step data matrix: tau1, tau2, h, y (4: measured state after the step) and
#: w (4: residual weights of q1, q2, dq1, dq2; 0 at substeps that do not end a measured step).
ND = 11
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


def _jit_options() -> dict[str, Any]:
    if shutil.which("gcc") is None and shutil.which("cc") is None:
        return {}
    return {"jit": True, "compiler": "shell", "jit_temp_suffix": True,
            "jit_options": {"compiler": "gcc" if shutil.which("gcc") else "cc",
                            "flags": ["-O2"], "verbose": False}}


def _wrap(e: Any) -> Any:
    return ca.atan2(ca.sin(e), ca.cos(e))


def _step_syms() -> tuple[Any, ...]:
    x = ca.SX.sym("x", NX)
    d = ca.SX.sym("d", ND)
    p = ca.SX.sym("p", NP)
    s = ca.SX.sym("s", NX)
    xn = rk4_expr(x, d[0:2], d[2], p)
    e = xn - d[3:7]
    r = ca.vertcat(_wrap(e[0]), _wrap(e[1]), e[2], e[3]) * s * d[7:11]
    return x, d, p, s, xn, r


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
    fc = ([x, c, d, p, s], [xn, c + ca.sumsqr(r)])
    fs = ([x, S, d, p, s], [xn, Sn, r, J])
    opts = _jit_options()
    if opts:
        try:
            return (ca.Function("sysid_cost_step", *fc, opts),
                    ca.Function("sysid_sens_step", *fs, opts), True)
        except RuntimeError as e:                                      # no working compiler
            warnings.warn(f"dp_sysid: C compilation of the fit functions failed ({e}); "
                          "using the CasADi virtual machine (slower)", stacklevel=2)
    return ca.Function("sysid_cost_step", *fc), ca.Function("sysid_sens_step", *fs), False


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
        wc = ca.Function("sysid_cost_win", [x0, d, p, s], [c[:, -1]])
        ws = ca.Function("sysid_sens_win", [x0, d, p, s], [r, J])
        self.cost_fn = BufferedFunction(wc.map("sysid_cost_wins", "serial", nw, [2, 3], []))
        self.sens_fn = BufferedFunction(ws.map("sysid_sens_wins", "serial", nw, [2, 3], []))
        self.batch = b
        self.set_data(b.data)

    def set_data(self, data: np.ndarray) -> None:
        for f in (self.cost_fn, self.sens_fn):
            f.inputs[0][...] = self.batch.x0.ravel(order="F")
            f.inputs[1][...] = data.ravel(order="F")
        self.keep = np.any(data[7:11] > 0, axis=0)

    def cost(self, p: np.ndarray, s: np.ndarray) -> float:
        f = self.cost_fn
        f.inputs[2][...] = p
        f.inputs[3][...] = s
        f()
        return float(f.outputs[0].sum())

    def sens(self, p: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(r (m, 4), A (m, 12, 4)) at the kept steps: A[j, k, i] = d r_i(step j) / d p_k."""
        f = self.sens_fn
        f.inputs[2][...] = p
        f.inputs[3][...] = s
        f()
        r = f.outputs[0].reshape(-1, NX)[self.keep]
        A = f.outputs[1].reshape(-1, NP, NX)[self.keep]
        return r, A


class Objective:
    """0.5 |r(p)|^2 of a WindowSet; residuals scaled by 1/scale and 1/sqrt(n_transitions).

    ``velocity_scale = inf`` drops the velocity residuals (angles only, like the rollout RMSE).
    """

    def __init__(self, ws: WindowSet, angle_scale_rad: float, velocity_scale: float) -> None:
        self.ws = ws
        vs = 0.0 if math.isinf(velocity_scale) else 1.0 / velocity_scale
        self.s = np.array([1 / angle_scale_rad, 1 / angle_scale_rad, vs, vs]) / math.sqrt(
            max(ws.n_transitions, 1))
        self._evals = [_BatchEval(b) for b in ws.batches]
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

    def trajectory_mse(self, p: np.ndarray) -> dict[str, np.ndarray]:
        """Unweighted mean squared residuals (4,) per trajectory (angles in rad^2)."""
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

    def cost(self, p: np.ndarray) -> float:
        self.n_cost += 1
        p = np.asarray(p, dtype=float)
        return 0.5 * sum(e.cost(p, self.s) for e in self._evals)

    def _sens(self, p: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        self.n_jac += 1
        p = np.asarray(p, dtype=float)
        return [e.sens(p, self.s) for e in self._evals]

    def residual_jacobian(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(r (m,), J (m, 12)) over the compute steps that end a measured step."""
        out = self._sens(p)
        r = np.concatenate([o[0].reshape(-1) for o in out])
        J = np.vstack([o[1].transpose(0, 2, 1).reshape(-1, NP) for o in out])
        return r, J

    def gauss_newton(self, p: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """(cost, gradient J^T r (12,), Gauss-Newton Hessian J^T J (12, 12))."""
        cost, g, H = 0.0, np.zeros(NP), np.zeros((NP, NP))
        for r, A in self._sens(p):
            cost += 0.5 * float(np.sum(r * r))
            g += np.einsum("jki,ji->k", A, r)
            H += np.tensordot(A, A, axes=([0, 2], [0, 2]))
        return cost, g, H


__all__ = ["Batch", "WindowSet", "Objective", "build_windows", "step_functions", "substeps_for"]
