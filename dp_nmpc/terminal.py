"""LQR cost-to-go at the upright equilibrium, used as terminal weight during the hold."""

from __future__ import annotations

import casadi as ca
import numpy as np
import scipy.linalg

from dp_model import BaseParams, rk4_expr, wrap_angle

X_UPRIGHT = np.array([np.pi, 0.0, 0.0, 0.0])


def upright_lqr_cost(params: BaseParams, active: list[int], Q: np.ndarray, R: np.ndarray,
                     dt: float, substeps: int) -> np.ndarray:
    """Solution P (4, 4) of the discrete Riccati equation for the node map at upright.

    The linearisation drops the smoothed Coulomb term: at dq = 0 its slope cf / eps acts as a
    very large viscous damping (tanh'(0) / 0.05 rad/s) that the joint does not show once it
    moves, and an LQR designed on it would believe the passive joint to be nearly locked.
    P is the infinite-horizon cost of the stage weights, so the finite horizon of the NMPC
    behaves like the LQR near upright (the spec's diagonal Qf is 20-250 times smaller).
    """
    pv = params.to_vector().copy()
    pv[8:10] = 0.0
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u", 2)
    xk = x
    for _ in range(substeps):
        xk = rk4_expr(xk, u, dt / substeps, pv)
    jac = ca.Function("upright_linearisation", [x, u], [ca.jacobian(xk, x), ca.jacobian(xk, u)])
    A, B = (np.array(m) for m in jac(X_UPRIGHT, np.zeros(2)))
    B = B[:, active]
    P = scipy.linalg.solve_discrete_are(A, B, np.diag(Q), np.diag(R))
    return 0.5 * (P + P.T)


def hold_start_index(X_ref: np.ndarray, tol: float = 1e-9) -> int:
    """First node from which the reference stays at rest upright (n if it never does)."""
    q1_err = np.abs(wrap_angle(X_ref[0] - np.pi))
    at_rest = (q1_err <= tol) & (np.abs(X_ref[1:]) <= tol).all(axis=0)
    k = X_ref.shape[1]
    while k > 0 and at_rest[k - 1]:
        k -= 1
    return k
