"""The spec's double-pendulum dynamics, written once in CasADi and reused everywhere.

State x = [q1, q2, dq1, dq2] (rad, rad/s; q1 from hanging, q2 relative), input
tau = [tau1, tau2] (N m), parameters p = the 12 base parameters in ``PARAM_NAMES`` order.

``xdot`` and ``rk4_step`` return CasADi expressions for symbolic arguments (OCPs, NMPC,
identification) and NumPy arrays for numeric ones; numeric calls accept a batch of states
as an (n, 4) array.  ``BufferedFunction`` calls a CasADi function on preallocated arrays in
well under a microsecond of C for loops that run thousands of times.
"""

from __future__ import annotations

import math
from functools import cache
from typing import Any

import casadi as ca
import numpy as np

from .params import EPS_RAD_S, PARAM_NAMES, V0_RAD_S, BaseParams, as_param_vector

NX = 4
NU = 2
NP = len(PARAM_NAMES)

_SYMBOLIC = (ca.SX, ca.MX)


def mass_matrix_expr(q2: Any, p: Any) -> tuple[Any, Any, Any]:
    """(M11, M12, M22) of the base-parameter model."""
    c2 = ca.cos(q2)
    return p[0] + 2 * p[1] * c2, p[2] + p[1] * c2, p[5]


def friction_expr(dq: Any, b: Any, cf: Any, d: Any, eps: float = EPS_RAD_S) -> Any:
    """Viscous + smoothed Coulomb + sqrt-drag friction torque of one joint, N m.

    ``eps`` is the spec's fixed 0.05 rad/s; only a controller's internal prediction model
    may ask for a wider smoothing (see dp_nmpc), never the plant or the identification.
    """
    return b * dq + cf * ca.tanh(dq / eps) + d * dq * ca.sqrt(dq**2 + V0_RAD_S**2)


def xdot_expr(x: Any, tau: Any, p: Any, eps: float = EPS_RAD_S) -> Any:
    """Symbolic forward dynamics M(q) ddq + h + G + tau_f = tau, solved for ddq."""
    q1, q2, dq1, dq2 = x[0], x[1], x[2], x[3]
    m11, m12, m22 = mass_matrix_expr(q2, p)
    s2 = ca.sin(q2)
    h1 = -p[1] * s2 * (2 * dq1 * dq2 + dq2**2)
    h2 = p[1] * s2 * dq1**2
    s12 = ca.sin(q1 + q2)
    g1 = p[3] * ca.sin(q1) + p[4] * s12
    g2 = p[4] * s12
    f1 = friction_expr(dq1, p[6], p[8], p[10], eps)
    f2 = friction_expr(dq2, p[7], p[9], p[11], eps)
    r1 = tau[0] - h1 - g1 - f1
    r2 = tau[1] - h2 - g2 - f2
    det = m11 * m22 - m12**2
    ddq1 = (m22 * r1 - m12 * r2) / det
    ddq2 = (m11 * r2 - m12 * r1) / det
    return ca.vertcat(dq1, dq2, ddq1, ddq2)


def rk4_expr(x: Any, tau: Any, dt: Any, p: Any, eps: float = EPS_RAD_S) -> Any:
    """One classic four-stage Runge-Kutta step of length ``dt`` with ``tau`` held."""
    k1 = xdot_expr(x, tau, p, eps)
    k2 = xdot_expr(x + dt / 2 * k1, tau, p, eps)
    k3 = xdot_expr(x + dt / 2 * k2, tau, p, eps)
    k4 = xdot_expr(x + dt * k3, tau, p, eps)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def energy_expr(x: Any, p: Any) -> Any:
    """Kinetic plus potential energy, J (zero potential at q1 = pi/2 level; hanging = -P4-P5)."""
    m11, m12, m22 = mass_matrix_expr(x[1], p)
    dq1, dq2 = x[2], x[3]
    kin = 0.5 * (m11 * dq1**2 + 2 * m12 * dq1 * dq2 + m22 * dq2**2)
    pot = -p[3] * ca.cos(x[0]) - p[4] * ca.cos(x[0] + x[1])
    return kin + pot


@cache
def _functions() -> dict[str, ca.Function]:
    x = ca.SX.sym("x", NX)
    tau = ca.SX.sym("tau", NU)
    dt = ca.SX.sym("dt")
    p = ca.SX.sym("p", NP)
    return {
        "xdot": ca.Function("xdot", [x, tau, p], [xdot_expr(x, tau, p)],
                            ["x", "tau", "p"], ["xdot"]),
        "rk4_step": ca.Function("rk4_step", [x, tau, dt, p], [rk4_expr(x, tau, dt, p)],
                                ["x", "tau", "dt", "p"], ["x_next"]),
        "energy": ca.Function("energy", [x, p], [energy_expr(x, p)], ["x", "p"], ["E"]),
    }


def xdot_function() -> ca.Function:
    """CasADi ``Function('xdot', [x(4), tau(2), p(12)], [xdot(4)])``."""
    return _functions()["xdot"]


def rk4_function() -> ca.Function:
    """CasADi ``Function('rk4_step', [x(4), tau(2), dt, p(12)], [x_next(4)])``."""
    return _functions()["rk4_step"]


def _is_symbolic(*args: Any) -> bool:
    return any(isinstance(a, _SYMBOLIC) for a in args)


def _call_numeric(fn: ca.Function, x: Any, others: list[Any], p: Any) -> np.ndarray:
    """Evaluate fn on one state (4,) or a batch (n, 4); other inputs may be per-sample too."""
    xa = np.asarray(x, dtype=float)
    pv = np.asarray(as_param_vector(p), dtype=float).reshape(-1, 1)
    if xa.ndim == 1:
        args = [xa.reshape(-1, 1)] + [np.asarray(o, dtype=float).reshape(-1, 1) for o in others]
        return np.asarray(fn(*args, pv)).reshape(-1)
    n = xa.shape[0]
    cols = [xa.T]
    for i, o in enumerate(others, start=1):
        oa = np.asarray(o, dtype=float)
        if oa.ndim == 2:                                  # (n, k) per-sample rows
            cols.append(oa.T)
        elif fn.size1_in(i) == 1 and oa.size == n:        # (n,) per-sample scalars
            cols.append(oa.reshape(1, n))
        else:                                             # one value for all samples
            cols.append(np.repeat(oa.reshape(-1, 1), n, axis=1))
    out = np.asarray(fn.map(n)(*cols, np.repeat(pv, n, axis=1))).T
    return out.reshape(-1) if fn.size1_out(0) == 1 else out


def xdot(x: Any, tau: Any, p: Any) -> Any:
    """State derivative. Symbolic in -> CasADi out; numbers (x (4,) or (n, 4)) -> NumPy out.

    ``p`` is a ``BaseParams``, a (12,) array or a CasADi symbol.
    """
    if _is_symbolic(x, tau, p):
        return xdot_function()(x, tau, as_param_vector(p))
    return _call_numeric(xdot_function(), x, [tau], p)


def rk4_step(x: Any, tau: Any, dt: Any, p: Any) -> Any:
    """One RK4 step of ``dt`` seconds (a scalar, or (n,) per-sample steps for a batch)."""
    if _is_symbolic(x, tau, dt, p):
        return rk4_function()(x, tau, dt, as_param_vector(p))
    return _call_numeric(rk4_function(), x, [tau, dt], p)


def energy(x: Any, p: Any) -> Any:
    """Total mechanical energy of the base-parameter model, J: a float for x (4,), (n,) for (n, 4)."""
    if _is_symbolic(x, p):
        return _functions()["energy"](x, as_param_vector(p))
    out = _call_numeric(_functions()["energy"], x, [], p)
    return float(out[0]) if np.ndim(x) == 1 else out


def rollout(x0: Any, taus: Any, dts: Any, p: BaseParams | Any, substeps: int = 1) -> np.ndarray:
    """Simulate RK4 from x0 with per-step torques (n, 2) and step lengths (n,) or a scalar.

    Returns (n + 1, 4). ``substeps`` splits each step into equal RK4 substeps.
    """
    taus = np.asarray(taus, dtype=float).reshape(-1, NU)
    n = taus.shape[0]
    dts = np.broadcast_to(np.asarray(dts, dtype=float), (n,))
    fn = multi_step_function(substeps)
    pv = np.asarray(as_param_vector(p), dtype=float)
    out = np.empty((n + 1, NX))
    out[0] = np.asarray(x0, dtype=float)
    step = BufferedFunction(fn)
    step.input("h")[...] = 0.0
    step.input("p")[...] = pv
    for k in range(n):
        step.input("x")[...] = out[k]
        step.input("tau")[...] = taus[k]
        step.input("h")[...] = dts[k] / substeps
        step()
        out[k + 1] = step.output("x_next")
    return out


@cache
def multi_step_function(substeps: int) -> ca.Function:
    """``Function('rk4_multi', [x, tau, h, p], [x_next])``: ``substeps`` RK4 steps of ``h``."""
    x = ca.SX.sym("x", NX)
    tau = ca.SX.sym("tau", NU)
    h = ca.SX.sym("h")
    p = ca.SX.sym("p", NP)
    xk = x
    for _ in range(int(substeps)):
        xk = rk4_expr(xk, tau, h, p)
    return ca.Function(f"rk4_multi_{substeps}", [x, tau, h, p], [xk],
                       ["x", "tau", "h", "p"], ["x_next"])


#: RK4's stability interval on the negative real axis is (-2.785, 0) ...
RK4_STABILITY_LIMIT = 2.785
#: ... the NMPC keeps its node and latency steps to this part of it, so that a small change of
#: the parameters does not cross it ...
RK4_STABLE_Z = 2.5
#: ... and predictions that a filter or the next update corrects only stay inside it.
RK4_STABLE_Z_MAX = 0.999 * RK4_STABILITY_LIMIT


@cache
def _velocity_jacobian(eps: float) -> ca.Function:
    x = ca.SX.sym("x", NX)
    p = ca.SX.sym("p", NP)
    return ca.Function("dxdot_ddq", [x, p], [ca.jacobian(xdot_expr(x, ca.SX.zeros(NU), p, eps)[2:], x[2:])])


def friction_stiffness(p: Any, eps: float = EPS_RAD_S) -> float:
    """Largest |eigenvalue| (1/s) of d(ddq)/d(dq) at rest, over the elbow angle.

    At dq = 0 the smoothed Coulomb term cf tanh(dq / eps) acts as a viscous damping cf / eps;
    divided by the joint inertia it is the model's fastest mode (1194 1/s for the cell-204
    benchmark model at eps = 0.1 rad/s, 538 1/s for cell 203).  An explicit RK4 step longer
    than 2.785 / this value amplifies velocity errors near rest instead of damping them.
    """
    jac = _velocity_jacobian(float(eps))
    pv = as_param_vector(p)
    worst = 0.0
    for q2 in np.linspace(0.0, 2.0 * np.pi, 9)[:-1]:
        a = np.array(jac([0.0, q2, 0.0, 0.0], pv))
        worst = max(worst, float(np.abs(np.linalg.eigvals(a)).max()))
    return worst


def stable_rk4_step_s(p: Any, eps: float = EPS_RAD_S, z_max: float = RK4_STABLE_Z) -> float:
    """Longest RK4 step (s) within ``z_max / friction_stiffness`` (inf without friction)."""
    lam = friction_stiffness(p, eps)
    return z_max / lam if lam > 0 else math.inf


def stable_rk4_substeps(duration_s: float, p: Any, eps: float = EPS_RAD_S, minimum: int = 1,
                        z_max: float = RK4_STABLE_Z) -> int:
    """RK4 substeps for ``duration_s`` so each stays inside ``z_max / friction_stiffness``."""
    lam = friction_stiffness(p, eps)
    need = math.ceil(duration_s * lam / z_max - 1e-9) if lam > 0 else 1
    return max(int(minimum), int(need), 1)


class BufferedFunction:
    """Call a CasADi Function on preallocated NumPy arrays (no per-call conversion).

    Write into ``input(name)[...]`` (or ``inputs[i]``), call, read ``output(name)``. Arrays
    are column-major flattened views of the dense inputs/outputs.
    """

    def __init__(self, fn: ca.Function) -> None:
        self.fn = fn
        self._buf, self._trigger = fn.buffer()
        self.inputs = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self.outputs = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        self._in = {n: i for i, n in enumerate(fn.name_in())}
        self._out = {n: i for i, n in enumerate(fn.name_out())}
        for i, a in enumerate(self.inputs):
            self._buf.set_arg(i, memoryview(a))
        for j, a in enumerate(self.outputs):
            self._buf.set_res(j, memoryview(a))

    def input(self, name: str) -> np.ndarray:
        """The buffer of input ``name`` (KeyError names the function's inputs)."""
        return self.inputs[self._index(self._in, name, "input")]

    def output(self, name: str) -> np.ndarray:
        return self.outputs[self._index(self._out, name, "output")]

    def bind_input(self, name: str, arr: np.ndarray) -> None:
        """Make ``arr`` (e.g. another function's output buffer) input ``name``: shared memory,
        no copy in the loop."""
        i = self._index(self._in, name, "input")
        if arr.shape != self.inputs[i].shape or arr.dtype != np.float64 or not arr.flags.c_contiguous:
            raise ValueError(f"{self.fn.name()}: input {name!r} needs a contiguous float64 array of "
                             f"shape {self.inputs[i].shape}, got {arr.dtype} {arr.shape}")
        self.inputs[i] = arr
        self._buf.set_arg(i, memoryview(arr))

    def _index(self, table: dict[str, int], name: str, kind: str) -> int:
        try:
            return table[name]
        except KeyError:
            raise KeyError(f"{self.fn.name()} has no {kind} {name!r}; it has {sorted(table)}") from None

    def __call__(self) -> None:
        self._trigger()


def params_vector(p: BaseParams | Any) -> np.ndarray:
    return np.asarray(as_param_vector(p), dtype=float).reshape(-1)
