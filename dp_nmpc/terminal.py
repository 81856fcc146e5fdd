"""LQR cost-to-go used as the NMPC's terminal weight: at the upright equilibrium (the hold), or
along the swing-up reference (a time-varying LQR's Riccati recursion, ``tracking_lqr_costs``)."""

from __future__ import annotations

import functools

import casadi as ca
import numpy as np
import scipy.linalg

from dp_model import BaseParams, rk4_expr, wrap_angle

X_UPRIGHT = np.array([np.pi, 0.0, 0.0, 0.0])


@functools.lru_cache(maxsize=8)
def _node_linearisation(dt: float, substeps: int) -> ca.Function:
    """(x, u, p) -> (A, B) of the node map of ``substeps`` RK4 steps over ``dt`` s; built once
    per process (a controller rebuild then only evaluates it)."""
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u", 2)
    p = ca.SX.sym("p", 12)
    xk = x
    for _ in range(substeps):
        xk = rk4_expr(xk, u, dt / substeps, p)
    return ca.Function("node_linearisation", [x, u, p], [ca.jacobian(xk, x), ca.jacobian(xk, u)])


def _no_coulomb(params: BaseParams) -> np.ndarray:
    """The parameter vector without the Coulomb terms (see ``upright_lqr_cost``)."""
    pv = params.to_vector().copy()
    pv[8:10] = 0.0
    return pv


def upright_lqr_cost(params: BaseParams, active: list[int], Q: np.ndarray, R: np.ndarray,
                     dt: float, substeps: int) -> np.ndarray:
    """Solution P (4, 4) of the discrete Riccati equation for the node map at upright.

    The linearisation drops the smoothed Coulomb term: at dq = 0 its slope cf / eps acts as a
    very large viscous damping (tanh'(0) / 0.05 rad/s) that the joint does not show once it
    moves, and an LQR designed on it would believe the passive joint to be nearly locked.
    P is the infinite-horizon cost of the stage weights, so the finite horizon of the NMPC
    behaves like the LQR near upright (the spec's diagonal Qf is 20-250 times smaller).
    """
    lin = _node_linearisation(dt, substeps)
    A, B = (np.array(m) for m in lin(X_UPRIGHT, np.zeros(2), _no_coulomb(params)))
    B = B[:, active]
    P = scipy.linalg.solve_discrete_are(A, B, np.diag(Q), np.diag(R))
    return 0.5 * (P + P.T)


def tracking_lqr_costs(params: BaseParams, active: list[int], Q: np.ndarray, R: np.ndarray,
                       dt: float, substeps: int, X_ref: np.ndarray, U_ref: np.ndarray,
                       P_end: np.ndarray, end: int) -> np.ndarray:
    """Cost-to-go P_k (n, 4, 4) of a time-varying LQR tracking the reference X_ref (4, n),
    U_ref (2, n-1) with the stage weights Q (4,), R (nu,) per node of ``dt`` s.

    The Riccati recursion runs backwards from node ``end`` (the reference's hold start), where
    P = ``P_end`` (the upright LQR's), on the node map linearised at each reference node (no
    Coulomb term, as ``upright_lqr_cost``); nodes from ``end`` on keep ``P_end``. As the NMPC's
    terminal weight it prices where the horizon leaves the state for the rest of the swing-up,
    not as if it were already upright (decision 0052).
    """
    n = X_ref.shape[1]
    end = int(min(max(end, 0), n - 1))
    Qm, Rm = np.diag(np.asarray(Q, dtype=float)), np.diag(np.asarray(R, dtype=float))
    out = np.empty((n, 4, 4))
    out[end:] = P_end
    if end == 0:
        return out
    lin = _node_linearisation(dt, substeps).map(end)
    As, Bs = (np.array(m) for m in lin(X_ref[:, :end], U_ref[:, :end], _no_coulomb(params)))
    P = np.asarray(P_end, dtype=float)
    for k in range(end - 1, -1, -1):
        A = As[:, 4 * k:4 * k + 4]
        B = Bs[:, 2 * k:2 * k + 2][:, active]
        PA, PB = P @ A, P @ B
        K = np.linalg.solve(Rm + B.T @ PB, PB.T @ A)
        P = Qm + A.T @ PA - PA.T @ B @ K
        P = 0.5 * (P + P.T)
        out[k] = P
    return out


def hold_start_index(X_ref: np.ndarray, tol: float = 1e-9) -> int:
    """First node from which the reference stays at rest upright (n if it never does)."""
    q1_err = np.abs(wrap_angle(X_ref[0] - np.pi))
    at_rest = (q1_err <= tol) & (np.abs(X_ref[1:]) <= tol).all(axis=0)
    k = X_ref.shape[1]
    while k > 0 and at_rest[k - 1]:
        k -= 1
    return k
