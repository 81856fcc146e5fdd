"""Symbolic construction of the RTI preparation (linearise + condense) and feedback set-up.

The multiple-shooting Gauss-Newton QP of the spec's tracking OCP is condensed onto the
torque increments du (nu per node) plus one velocity slack per (node, joint):

    min  1/2 v' H v + (g0 + F d)' v      v = [du_0 .. du_{N-1}, s_1 .. s_N]
    s.t. dq_k(v, d) - s_k <= dq_max,  dq_k(v, d) + s_k >= -dq_max,  s >= 0,  u bounds,

where d = x0 - xbar_0 is the only quantity the measurement changes.  One slack per
(node, joint) for both sides is exact for the spec's penalty sum Z/2 (vl^2 + vu^2) + z (vl + vu),
since at most one side of a bound can be violated.

Condensing uses the O(N^2) backward recursions (lambda_k = v_k + A_k' lambda_{k+1}), not the
O(N^3) product Gamma' Q Gamma, which keeps the generated C small enough to compile in seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from dp_model import EPS_RAD_S, NP, NX, rk4_expr, wrap_angle


@dataclass(frozen=True)
class QpLayout:
    """Sizes of the condensed QP: ``nu`` torques per node over ``N`` nodes, ``m`` soft rows.

    Of the 2N node velocities (nodes 1..N, two joints) the preparation keeps the ``m`` closest
    to the bound as soft constraints with one slack each; the others are far enough from it
    that they cannot be active after one step (``m`` = 2N keeps all of them).
    """

    N: int
    nu: int
    m: int

    @property
    def n_du(self) -> int:
        return self.N * self.nu

    @property
    def n_vel(self) -> int:
        return 2 * self.N

    @property
    def nv(self) -> int:
        return self.n_du + self.m

    @property
    def nc(self) -> int:
        return 2 * self.m

    @property
    def n_weights(self) -> int:
        return 4 + 16 + self.nu + 4   # Q diag, Qf (4x4, column-major), R diag, Z, z, dq_max, dt


def _selection(active: list[int]) -> ca.DM:
    E = ca.DM.zeros(2, len(active))
    for col, j in enumerate(active):
        E[j, col] = 1.0
    return E


def build_stage_linearisation(active: list[int], substeps: int, eps: float = EPS_RAD_S) -> ca.Function:
    """``lin(x, u, p, h) -> (f, A, B)``: one node of ``h`` seconds = ``substeps`` RK4 steps.

    The smoothed Coulomb term (eps = 0.05 rad/s) makes the model stiff near dq = 0: with the
    cell-203 inertias its eigenvalue reaches about -1000 1/s, so one RK4 step of 20 ms has a
    growth factor of ~5000 (RK4 is stable only for h * lambda > -2.79).  Substeps of <= 2.5 ms
    keep the prediction and its sensitivities bounded.
    """
    E = _selection(active)
    xs = ca.SX.sym("x", NX)
    us = ca.SX.sym("u", len(active))
    p = ca.SX.sym("p", NP)
    h = ca.SX.sym("h")
    xk = xs
    for _ in range(substeps):
        xk = rk4_expr(xk, E @ us, h / substeps, p, eps)
    return ca.Function("rti_stage", [xs, us, p, h], [xk, ca.jacobian(xk, xs), ca.jacobian(xk, us)],
                       ["x", "u", "p", "h"], ["f", "A", "B"])


def build_preparation(N: int, active: list[int], substeps: int = 8, eps: float = EPS_RAD_S,
                      single_shooting: bool = True, m: int = 6) -> tuple[ca.Function, QpLayout]:
    """``prep(xbar, ubar, xref, uref, p, w) -> (H, g0, F, Gv, Vc, CV, Phi, Gam, c, xbar_sim)``.

    xbar (4, N+1), ubar (nu, N), xref (4, N+1), uref (nu, N), p (12,), w (weights).
    Torque block of the QP: H (nu N, nu N), gradient g0 + F d (F (nu N, 4)).  Node velocities
    dq_{1..N} = Vc + CV d + Gv du (2N rows).  Phi (4N, 4), Gam (4N, nu N), c (4N,): the
    condensed state map dx_{1..N} = Phi d + Gam du + c.  xbar_sim: the linearisation
    trajectory (single shooting: re-simulated from xbar_0).

    The stage function is generated once and mapped over the nodes, so the C code holds one
    copy of the (substepped) integrator and its Jacobians, plus the O(N^2) condensing.
    """
    nu = len(active)
    L = QpLayout(N, nu, m)
    stage = build_stage_linearisation(active, substeps, eps)
    xbar = ca.SX.sym("xbar", NX, N + 1)
    ubar = ca.SX.sym("ubar", nu, N)
    xref = ca.SX.sym("xref", NX, N + 1)
    uref = ca.SX.sym("uref", nu, N)
    p = ca.SX.sym("p", NP)
    w = ca.SX.sym("w", L.n_weights)
    fa = ca.SX.sym("f_all", NX, N)
    Aa = ca.SX.sym("A_all", NX, NX * N)
    Ba = ca.SX.sym("B_all", NX, nu * N)
    Q = ca.diag(w[0:4])
    Qf = ca.reshape(w[4:20], 4, 4)
    R = ca.diag(w[20:20 + nu])
    A_ = [Aa[:, NX * k:NX * (k + 1)] for k in range(N)]
    B_ = [Ba[:, nu * k:nu * (k + 1)] for k in range(N)]
    r_ = [fa[:, k] - xbar[:, k + 1] for k in range(N)]

    # Forward: Phi_k, c_k, Gam_{k,j} (k = 0..N).
    Phi = [ca.SX.eye(NX)]
    c = [ca.SX.zeros(NX)]
    Gam: list[list[ca.SX]] = [[]]
    for k in range(N):
        Phi.append(A_[k] @ Phi[k])
        c.append(A_[k] @ c[k] + r_[k])
        Gam.append([A_[k] @ Gam[k][j] for j in range(k)] + [B_[k]])

    Qk = [None] + [Q] * (N - 1) + [Qf]
    e = []
    for k in range(N + 1):
        dk = xbar[:, k] - xref[:, k]
        e.append(ca.vertcat(wrap_angle(dk[0]), wrap_angle(dk[1]), dk[2], dk[3]))
    eu = [ubar[:, k] - uref[:, k] for k in range(N)]

    def backward(v: list[ca.SX], start: int) -> list[ca.SX | None]:
        """lambda_k = v_k + A_k' lambda_{k+1}, k = N..start+1; returns B_i' lambda_{i+1}."""
        out: list[ca.SX | None] = [None] * N
        lam = None
        for k in range(N, start, -1):
            lam = v[k] if lam is None else v[k] + A_[k].T @ lam
            out[k - 1] = B_[k - 1].T @ lam
        return out

    # Gradient (constant part) and its d-dependence.
    y = [None] + [Qk[k] @ (c[k] + e[k]) for k in range(1, N + 1)]
    gu = backward(y, 0)
    Psi = [None] + [Qk[k] @ Phi[k] for k in range(1, N + 1)]
    Fu = backward(Psi, 0)
    g0 = ca.vertcat(*[gu[i] + R @ eu[i] for i in range(N)])
    F = ca.vertcat(*[Fu[i] for i in range(N)])

    # Hessian, column block by column block (lower triangle, then mirrored).
    Huu = [[ca.SX.zeros(nu, nu) for _ in range(N)] for _ in range(N)]
    for j in range(N):
        v = [None] * (N + 1)
        for k in range(j + 1, N + 1):
            v[k] = Qk[k] @ Gam[k][j]
        col = backward(v, j)
        for i in range(j, N):
            Huu[i][j] = col[i]
            if i != j:
                Huu[j][i] = col[i].T
        Huu[j][j] = Huu[j][j] + R
    H = ca.blockcat(Huu)

    # Node velocities dq_k, k = 1..N: Vc + CV d + Gv du.
    Gv = ca.SX.zeros(L.n_vel, L.n_du)
    Vc, CV = [], []
    for k in range(1, N + 1):
        rows = slice(2 * (k - 1), 2 * k)
        for j in range(k):
            Gv[rows, j * nu:(j + 1) * nu] = Gam[k][j][2:4, :]
        Vc.append(xbar[2:4, k] + c[k][2:4])
        CV.append(Phi[k][2:4, :])

    GamFull = ca.SX.zeros(NX * N, L.n_du)
    for k in range(1, N + 1):
        for j in range(k):
            GamFull[NX * (k - 1):NX * k, j * nu:(j + 1) * nu] = Gam[k][j]
    condense = ca.Function(
        "rti_condense", [fa, Aa, Ba, xbar, ubar, xref, uref, w],
        [ca.densify(H), ca.densify(g0), ca.densify(F), ca.densify(Gv), ca.densify(ca.vertcat(*Vc)),
         ca.densify(ca.vertcat(*CV)), ca.densify(ca.vertcat(*Phi[1:])), ca.densify(GamFull),
         ca.densify(ca.vertcat(*c[1:]))])
    mx = {n: ca.MX.sym(n, *sym.shape) for n, sym in
          (("xbar", xbar), ("ubar", ubar), ("xref", xref), ("uref", uref), ("p", p), ("w", w))}
    h = mx["w"][L.n_weights - 1]
    if single_shooting:
        # Re-simulate the nonlinear model from xbar_0 with ubar: no gaps (r_k = 0), so the
        # QP is the exact Gauss-Newton step of the single-shooting problem; robust to the
        # poor 20 ms linearisation of the friction kink that makes gapped iterates oscillate.
        acc = stage.mapaccum("rti_stage_acc", N, [0], [0])
        f_all, A_all, B_all = acc(mx["xbar"][:, 0], mx["ubar"], ca.repmat(mx["p"], 1, N),
                                  ca.repmat(h, 1, N))
        xbar_used = ca.horzcat(mx["xbar"][:, 0], f_all)
    else:
        f_all, A_all, B_all = stage.map(N)(mx["xbar"][:, :N], mx["ubar"], ca.repmat(mx["p"], 1, N),
                                           ca.repmat(h, 1, N))
        xbar_used = mx["xbar"]
    outs = condense(f_all, A_all, B_all, xbar_used, mx["ubar"], mx["xref"], mx["uref"], mx["w"])
    prep = ca.Function("rti_prep", list(mx.values()), [*outs, xbar_used], list(mx.keys()),
                       ["H", "g0", "F", "Gv", "Vc", "CV", "Phi", "Gam", "c", "xbar_sim"])
    return prep, L


def build_feedback_setup(N: int, active: list[int], eps: float = EPS_RAD_S, m: int = 6,
                         latency_substeps: int = 1) -> ca.Function:
    """``fb(x_meas, u_prev, xbar0, ubar, g0, F, Vs, CVs, lbu, ubu, slew, tau_lat, p, vmax, z)``.

    Returns (g, lba, uba, lbx, ubx, d, x0): the measurement-dependent QP data for the torque
    increments and the ``m`` screened soft rows (Vs (m,), CVs (m, 4): their velocity offset and
    d-sensitivity).  The measured angles are first moved by whole turns onto the branch of
    xbar0 (continuous angles, error wrapped consistently), then predicted ``tau_lat`` seconds
    ahead with the previous command in ``latency_substeps`` RK4 steps (the plant applies a
    command a period or more late; one 7.5-ms step of a model with stiff friction near rest
    would multiply a velocity error by up to 180, see ``dp_model.friction_stiffness``).
    """
    nu = len(active)
    L = QpLayout(N, nu, m)
    E = _selection(active)
    x_meas = ca.SX.sym("x_meas", NX)
    u_prev = ca.SX.sym("u_prev", 2)
    xbar0 = ca.SX.sym("xbar0", NX)
    ubar = ca.SX.sym("ubar", nu, N)
    g0 = ca.SX.sym("g0", L.n_du)
    F = ca.SX.sym("F", L.n_du, NX)
    Vs = ca.SX.sym("Vs", m)
    CVs = ca.SX.sym("CVs", m, NX)
    lbu = ca.SX.sym("lbu", nu)
    ubu = ca.SX.sym("ubu", nu)
    slew = ca.SX.sym("slew", nu)
    tau_lat = ca.SX.sym("tau_lat")
    p = ca.SX.sym("p", NP)
    vmax = ca.SX.sym("vmax")
    z = ca.SX.sym("z")

    two_pi = 2 * ca.pi
    q = x_meas[0:2] - two_pi * ca.floor((x_meas[0:2] - xbar0[0:2]) / two_pi + 0.5)
    xs = ca.vertcat(q, x_meas[2:4])
    n_lat = max(int(latency_substeps), 1)
    x0 = xs
    for _ in range(n_lat):
        x0 = rk4_expr(x0, u_prev, tau_lat / n_lat, p, eps)
    d = x0 - xbar0
    g = ca.vertcat(g0 + F @ d, z * ca.SX.ones(m))
    vel = Vs + CVs @ d
    big = 1e20
    # Rows: dq - s <= vmax (upper), dq + s >= -vmax (lower); one slack per screened row.
    lba = ca.vertcat(-big * ca.SX.ones(m), -vmax - vel)
    uba = ca.vertcat(vmax - vel, big * ca.SX.ones(m))
    u_prev_a = E.T @ u_prev
    lb0 = ca.fmin(ca.fmax(lbu, u_prev_a - slew), ubu)
    ub0 = ca.fmax(ca.fmin(ubu, u_prev_a + slew), lb0)
    lbu_all = ca.vertcat(lb0, ca.repmat(lbu, N - 1, 1))
    ubu_all = ca.vertcat(ub0, ca.repmat(ubu, N - 1, 1))
    ub_flat = ca.vec(ubar)
    # Slacks are left free below: with s >= 0 DAQP must activate every slack bound in each
    # solve (the unconstrained slack optimum is -z/Z). Free slacks give the spec's penalty
    # Z/2 v^2 + z v for any violation v >= 0 exactly (same value and slope); they differ only
    # in the z/Z = 0.01 rad/s band below dq_max, where the penalty starts early.
    lbx = ca.vertcat(lbu_all - ub_flat, -big * ca.SX.ones(m))
    ubx = ca.vertcat(ubu_all - ub_flat, big * ca.SX.ones(m))
    return ca.Function(
        "rti_feedback_setup",
        [x_meas, u_prev, xbar0, ubar, g0, F, Vs, CVs, lbu, ubu, slew, tau_lat, p, vmax, z],
        [ca.densify(g), lba, uba, lbx, ubx, d, x0],
        ["x_meas", "u_prev", "xbar0", "ubar", "g0", "F", "Vs", "CVs", "lbu", "ubu", "slew",
         "tau_lat", "p", "vmax", "z"],
        ["g", "lba", "uba", "lbx", "ubx", "d", "x0"])


def qp_structure(L: QpLayout, slack_Z: float) -> tuple[ca.Sparsity, ca.Sparsity, np.ndarray,
                                                        np.ndarray]:
    """Dense sparsity of H and A plus their constant parts (slack blocks), column-major.

    H = [[Huu, 0], [0, Z I_m]], A = [[Gv_sel, -I_m], [Gv_sel, I_m]].
    """
    H = np.zeros((L.nv, L.nv))
    H[L.n_du:, L.n_du:] = slack_Z * np.eye(L.m)
    A = np.zeros((L.nc, L.nv))
    A[:L.m, L.n_du:] = -np.eye(L.m)
    A[L.m:, L.n_du:] = np.eye(L.m)
    return ca.Sparsity.dense(L.nv, L.nv), ca.Sparsity.dense(L.nc, L.nv), H, A
