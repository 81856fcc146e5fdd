"""Model-light Kalman filter of each joint's angle, velocity and acceleration (no ROS, no model).

Per joint, state [q, dq, ddq, lag] with white jerk of spectral density ``sigma_jerk**2``
(continuous-time; the exact discretisation over each *measured* step). Measurements: the
unwrapped position, SD ``sigma_q`` plus ``sigma_t * |dq|`` (a sample-time error of
``sigma_t`` s shifts the position by dq * sigma_t), and the hardware velocity modelled as
lagging by ``lag`` s: dq_hw = dq - lag * ddq, SD ``sigma_dq_hw``. The applied torque is not
used, so a torque timing error cannot affect it; the lag is compensated with the acceleration
the filter estimates from the positions and the hardware velocity themselves.

A reading's age (the cell answers with its last internal cycle's state) is one per sample: it
moves both joints' positions and hardware velocities along the motion together, by -a * [dq0,
ddq0, dq1, ddq1]. ``sigma_age`` (SD of a, s) adds that as correlated measurement noise, so the
two joints are one filter of 8 states. On the real recordings the implied ages of the two
joints correlate 0.97-0.99 (docs/decisions/0050).

A position innovation beyond ``gate`` standard deviations (a stale position behind a late
stamp) is not used for that step (the hardware velocity still is); one beyond ``reset_rad``
re-initialises the joint's filter from the measurement.

``KinematicBank`` runs C filters with different settings side by side on the same samples
(leading axis C): the tuning (``dp_estimator.tuning``) a whole grid at once.  The estimator runs
one filter, ``KinematicFilter``: the same step as one CasADi function (a sixth of the bank's
NumPy time per sample on the real-time path); ``tests/test_estimator.py`` holds the two to
the same estimates.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import cache

import casadi as ca
import numpy as np

from dp_model.dynamics import BufferedFunction

from .noise import NoiseMonitor, noise_scale

_IGNORE_VAR = 1.0e12      # measurement variance that removes the position from a correction
INIT_SIGMA_ACC_RAD_S2 = 100.0   # SD of the acceleration at (re-)initialisation


class KinematicBank:
    """C kinematic filters on two joints. Settings are (C,) arrays (or scalars).

    Both joints are one filter of 8 states (``x`` (C, 2, 4): per joint [q, dq, ddq, lag]; ``P``
    (C, 8, 8), index 4 * joint + state): their dynamics are independent, but a reading's age is
    one per sample, so with ``sigma_age`` > 0 their measurement errors are correlated.
    """

    def __init__(self, sigma_jerk, sigma_q, sigma_t, sigma_dq_hw, lag, gate: float = 8.0,
                 reset_rad: float = 0.5, lag_rate=0.0, sigma_lag0=0.0,
                 max_lag_s: float = 0.01, sigma_age=0.0) -> None:
        arrs = np.broadcast_arrays(*(np.atleast_1d(np.asarray(v, dtype=float)) for v in
                                     (sigma_jerk, sigma_q, sigma_t, sigma_dq_hw, lag, lag_rate,
                                      sigma_lag0, sigma_age)))
        self.sj2, sq, self.st, sv, lag0, lr, sl0, sa = (a.copy() for a in arrs)
        self.sj2 = self.sj2**2
        self.sq2, self.sv2, self.sl2, self.sa2 = sq**2, sv**2, lr**2, sa**2
        self.C = lag0.size
        self.gate, self.reset_rad = float(gate), float(reset_rad)
        self.max_lag_s = float(max_lag_s)
        # state per joint [q, dq, ddq, lag]: the lag is a constant (P = 0, lag_rate = 0) or a
        # random walk estimated from the data (sigma_lag0, lag_rate > 0)
        self.x = np.zeros((self.C, 2, 4))
        self.P = np.zeros((self.C, 8, 8))
        self.x[:, :, 3] = lag0[:, None]
        self.P[:, 3, 3] = self.P[:, 7, 7] = sl0**2
        self.sv_scale2 = np.ones(2)   # per joint: factor on sigma_dq_hw**2 (measured noise level)
        self.gated = np.zeros((self.C, 2), dtype=bool)   # last step: position not used
        self.resets = np.zeros((self.C, 2), dtype=bool)  # last step: re-initialised
        self.track_loglik = False     # True: ``loglik`` (C,) sums the innovations' log densities
        self.loglik = np.zeros(self.C)

    def init(self, q: np.ndarray, dq_hw: np.ndarray, mask: np.ndarray | None = None) -> None:
        """(Re-)initialise from a sample: q (2,) rad, dq_hw (2,) rad/s; ``mask`` (C, 2) or all.
        A joint's lag estimate and its variance are kept; its covariance with the rest is not."""
        m = np.ones((self.C, 2), dtype=bool) if mask is None else mask
        for j in range(2):
            mj = m[:, j]
            if not mj.any():
                continue
            i = 4 * j
            lag_var = self.P[mj, i + 3, i + 3].copy()
            self.x[mj, j, 0:3] = (q[j], dq_hw[j], 0.0)
            self.P[mj, i:i + 4, :] = 0.0
            self.P[mj, :, i:i + 4] = 0.0
            self.P[mj, i, i] = self.sq2[mj]
            self.P[mj, i + 1, i + 1] = self.sv2[mj]
            self.P[mj, i + 2, i + 2] = INIT_SIGMA_ACC_RAD_S2**2
            self.P[mj, i + 3, i + 3] = lag_var

    def step(self, dt: float, q: np.ndarray, dq_hw: np.ndarray) -> np.ndarray:
        """Predict over ``dt`` > 0 s and correct with q (2,) rad (continuous), dq_hw (2,) rad/s;
        returns the velocity estimates (C, 2) rad/s."""
        F1 = np.array([[1.0, dt, 0.5 * dt * dt, 0.0], [0.0, 1.0, dt, 0.0], [0.0, 0.0, 1.0, 0.0],
                       [0.0, 0.0, 0.0, 1.0]])
        Qb = np.array([[dt**5 / 20, dt**4 / 8, dt**3 / 6, 0.0],
                       [dt**4 / 8, dt**3 / 3, dt**2 / 2, 0.0],
                       [dt**3 / 6, dt**2 / 2, dt, 0.0],
                       [0.0, 0.0, 0.0, 0.0]])
        F = np.zeros((8, 8))
        F[:4, :4] = F[4:, 4:] = F1
        Q = np.zeros((self.C, 8, 8))
        Q[:, :4, :4] = Q[:, 4:, 4:] = self.sj2[:, None, None] * Qb
        Q[:, 3, 3] = Q[:, 7, 7] = self.sl2 * dt
        x = self.x.reshape(self.C, 8) @ F.T
        P = F @ self.P @ F.T + Q
        xj = x.reshape(self.C, 2, 4)
        # h(x) = [q0, dq0 - lag0 * ddq0, q1, dq1 - lag1 * ddq1], linearised at the prediction
        H = np.zeros((self.C, 4, 8))
        R = np.zeros((self.C, 4, 4))
        for j in range(2):
            H[:, 2 * j, 4 * j] = 1.0
            H[:, 2 * j + 1, 4 * j + 1] = 1.0
            H[:, 2 * j + 1, 4 * j + 2] = -xj[:, j, 3]
            H[:, 2 * j + 1, 4 * j + 3] = -xj[:, j, 2]
            R[:, 2 * j, 2 * j] = self.sq2 + (self.st * xj[:, j, 1]) ** 2
            R[:, 2 * j + 1, 2 * j + 1] = self.sv2 * self.sv_scale2[j]
        # a reading a s old moves every value along the motion: d z / d a = -[dq0, ddq0, dq1, ddq1]
        J = xj[:, :, 1:3].reshape(self.C, 4)
        R += self.sa2[:, None, None] * J[:, :, None] * J[:, None, :]
        z = np.array([q[0], dq_hw[0], q[1], dq_hw[1]])
        zp = np.stack([xj[:, 0, 0], xj[:, 0, 1] - xj[:, 0, 3] * xj[:, 0, 2],
                       xj[:, 1, 0], xj[:, 1, 1] - xj[:, 1, 3] * xj[:, 1, 2]], axis=-1)
        innov = z - zp
        PHt = P @ np.swapaxes(H, -1, -2)
        HPHt = H @ PHt
        S = HPHt + R
        self.gated = np.abs(innov[:, 0::2]) > self.gate * np.sqrt(S[:, [0, 2], [0, 2]])
        for j in range(2):            # a gated position leaves the correction
            g = self.gated[:, j]
            if g.any():
                R[g, 2 * j, :] = 0.0
                R[g, :, 2 * j] = 0.0
                R[g, 2 * j, 2 * j] = _IGNORE_VAR
        if self.gated.any():
            S = HPHt + R
        K = np.swapaxes(np.linalg.solve(S, np.swapaxes(PHt, -1, -2)), -1, -2)     # (C, 8, 4)
        if self.track_loglik:
            quad = np.einsum("ci,ci->c", innov, np.linalg.solve(S, innov[..., None])[..., 0])
            self.loglik += -0.5 * (np.linalg.slogdet(S)[1] + quad + 4.0 * np.log(2.0 * np.pi))
        xn = x + np.einsum("cnm,cm->cn", K, innov)
        IKH = np.eye(8) - K @ H       # Joseph form: the plain update lost P's definiteness here
        P = IKH @ P @ np.swapaxes(IKH, -1, -2) + K @ R @ np.swapaxes(K, -1, -2)
        self.P = 0.5 * (P + np.swapaxes(P, -1, -2))
        self.x = xn.reshape(self.C, 2, 4)
        for j in range(2):
            i = 4 * j + 3
            out = (self.x[:, j, 3] < 0.0) | (self.x[:, j, 3] > self.max_lag_s)
            if out.any():             # kept in range, decoupled from the state there
                self.x[out, j, 3] = np.clip(self.x[out, j, 3], 0.0, self.max_lag_s)
                v = self.P[out, i, i].copy()
                self.P[out, i, :] = 0.0
                self.P[out, :, i] = 0.0
                self.P[out, i, i] = v
        self.resets = np.abs(innov[:, 0::2]) > self.reset_rad
        if self.resets.any():
            self.init(q, dq_hw, self.resets)
        return self.x[:, :, 1]


@cache
def filter_step_function() -> ca.Function:
    """``KinematicBank.step`` of one filter as a CasADi function: (x (8,) [q, dq, ddq, lag] per
    joint, P (64,) the 8x8 covariance row-major, dt, z (4,) [q0, dq_hw0, q1, dq_hw1], s (7,)
    [sigma_jerk**2, sigma_q**2, sigma_t, lag_rate**2, gate, max_lag, sigma_age**2], sv2 (2,) the
    hardware velocity's variance per joint) -> (x+, P+, gated (2,), position innovation (2,))."""
    x, P, dt = ca.SX.sym("x", 8), ca.SX.sym("P", 64), ca.SX.sym("dt")
    z, s, sv2 = ca.SX.sym("z", 4), ca.SX.sym("s", 7), ca.SX.sym("sv2", 2)
    sj2, sq2, st, sl2, gate, max_lag, sa2 = (s[i] for i in range(7))
    F = ca.SX.eye(8)
    Qb = ca.SX.zeros(4, 4)
    for (i, j), v in {(0, 0): dt**5 / 20, (0, 1): dt**4 / 8, (0, 2): dt**3 / 6, (1, 1): dt**3 / 3,
                      (1, 2): dt**2 / 2, (2, 2): dt}.items():
        Qb[i, j] = Qb[j, i] = v
    Q = ca.SX.zeros(8, 8)
    for b in (0, 4):
        F[b, b + 1], F[b, b + 2], F[b + 1, b + 2] = dt, 0.5 * dt * dt, dt
        Q[b:b + 4, b:b + 4] = sj2 * Qb
        Q[b + 3, b + 3] = sl2 * dt
    xp = F @ x
    Pp = F @ ca.reshape(P, 8, 8).T @ F.T + Q
    H = ca.SX.zeros(4, 8)
    R = ca.SX.zeros(4, 4)
    zp, J = [], []
    for j in range(2):
        b = 4 * j
        H[2 * j, b], H[2 * j + 1, b + 1] = 1, 1
        H[2 * j + 1, b + 2], H[2 * j + 1, b + 3] = -xp[b + 3], -xp[b + 2]
        R[2 * j, 2 * j] = sq2 + (st * xp[b + 1]) ** 2
        R[2 * j + 1, 2 * j + 1] = sv2[j]
        zp += [xp[b], xp[b + 1] - xp[b + 3] * xp[b + 2]]
        J += [xp[b + 1], xp[b + 2]]
    Jv = ca.vertcat(*J)
    R = R + sa2 * (Jv @ Jv.T)
    innov = z - ca.vertcat(*zp)
    HPHt = H @ Pp @ H.T
    S = HPHt + R
    gated = []
    for j in range(2):
        g = ca.fabs(innov[2 * j]) > gate * ca.sqrt(S[2 * j, 2 * j])
        gated.append(g)
        for k in range(4):
            R[2 * j, k] = ca.if_else(g, 0, R[2 * j, k])
            R[k, 2 * j] = ca.if_else(g, 0, R[k, 2 * j])
        R[2 * j, 2 * j] = ca.if_else(g, _IGNORE_VAR, R[2 * j, 2 * j])
    S = HPHt + R
    K = ca.solve(S, H @ Pp).T
    xn = xp + K @ innov
    IKH = ca.SX.eye(8) - K @ H
    Pn = IKH @ Pp @ IKH.T + K @ R @ K.T
    Pn = 0.5 * (Pn + Pn.T)
    for i in (3, 7):
        out = ca.logic_or(xn[i] < 0, xn[i] > max_lag)   # kept in range, decoupled from the state
        xn[i] = ca.fmin(ca.fmax(xn[i], 0), max_lag)
        for k in range(8):
            if k != i:
                Pn[i, k] = ca.if_else(out, 0, Pn[i, k])
                Pn[k, i] = ca.if_else(out, 0, Pn[k, i])
    return ca.Function("kinematic_step", [x, P, dt, z, s, sv2],
                       [xn, ca.reshape(Pn.T, 64, 1), ca.vertcat(*gated), innov[0::2]],
                       ["x", "P", "dt", "z", "s", "sv2"], ["x_next", "P_next", "gated", "innov_q"])


class KinematicFilter(KinematicBank):
    """One kinematic filter (C = 1) whose step is ``filter_step_function``: the bank's
    attributes (``x`` (1, 2, 4), ``P`` (1, 8, 8), ``gated``, ``resets``, ``sv_scale2``) and
    ``init``, with ``step`` on preallocated buffers.  Settings are scalars."""

    def __init__(self, *args, step_function: ca.Function | None = None, **kwargs) -> None:
        """``KinematicBank``'s arguments; ``step_function``: ``filter_step_function()``
        compiled (default: the CasADi function itself)."""
        super().__init__(*args, **kwargs)
        if self.C != 1:
            raise ValueError(f"KinematicFilter: one filter, got {self.C} settings")
        self._fn = fn = BufferedFunction(step_function or filter_step_function())
        fn.input("s")[...] = [self.sj2[0], self.sq2[0], self.st[0], self.sl2[0], self.gate,
                              self.max_lag_s, self.sa2[0]]
        self._x_in, self._P_in = fn.input("x"), fn.input("P")
        self._dt, self._z, self._sv2 = fn.input("dt"), fn.input("z"), fn.input("sv2")
        self._x_out, self._P_out = fn.output("x_next"), fn.output("P_next")
        self._g, self._iq = fn.output("gated"), fn.output("innov_q")

    def step(self, dt: float, q: np.ndarray, dq_hw: np.ndarray) -> np.ndarray:
        self._x_in[...] = self.x.reshape(8)
        self._P_in[...] = self.P.reshape(64)
        self._dt[0] = dt
        z = self._z
        z[0], z[1], z[2], z[3] = q[0], dq_hw[0], q[1], dq_hw[1]
        self._sv2[...] = self.sv2[0] * self.sv_scale2
        self._fn()
        self.x = self._x_out.reshape(1, 2, 4).copy()
        self.P = self._P_out.reshape(1, 8, 8).copy()
        self.gated = self._g.reshape(1, 2) > 0.5
        self.resets = np.abs(self._iq.reshape(1, 2)) > self.reset_rad
        if self.resets.any():
            self.init(q, dq_hw, self.resets)
        return self.x[:, :, 1]


def replay_bank(bank: KinematicBank, t: np.ndarray, q: np.ndarray, dq_hw: np.ndarray,
                gap_s: float, noise: NoiseMonitor | None = None,
                noise_ref: Sequence[float] = (1.0, 1.0),
                lag_priors: np.ndarray | None = None) -> np.ndarray:
    """Velocity estimates (C, N, 2) of ``bank`` on a recording (t (N,) s, q (N, 2) rad unwrapped
    or not, dq_hw (N, 2) rad/s), with ``VelocityEstimator``'s handling of repeated samples
    (estimate unchanged) and gaps longer than ``gap_s`` (re-initialised); with ``noise``, its
    widening of the hardware velocity's SD by the measured noise over ``noise_ref``.

    ``lag_priors`` (C,) s: each row's lag is set before every step by a ``LagRegression`` with
    that prior (``lag_source="regression"``; the bank should then have no lag state)."""
    from .lag_regression import LagRegression

    qc = np.unwrap(np.asarray(q, dtype=float), axis=0)
    out = np.empty((bank.C, t.size, 2))
    rows: list[tuple[np.ndarray, LagRegression]] = []     # (bank rows, their regression)
    if lag_priors is not None:
        pri = np.broadcast_to(np.asarray(lag_priors, dtype=float), (bank.C,))
        rows = [(np.flatnonzero(pri == v), LagRegression(min(float(v), bank.max_lag_s), bank.max_lag_s))
                for v in np.unique(pri)]
    bank.init(qc[0], dq_hw[0])
    if noise is not None:
        noise.restart(qc[0], dq_hw[0])
    out[:, 0] = bank.x[:, :, 1]
    t_last = t[0]
    for k in range(1, t.size):
        dt = t[k] - t_last
        if dt <= 0.0:
            out[:, k] = bank.x[:, :, 1]
            continue
        if dt > gap_s:
            bank.init(qc[k], dq_hw[k])
            for _, reg in rows:
                reg.reset()
            if noise is not None:
                noise.restart(qc[k], dq_hw[k])
        else:
            for idx, reg in rows:
                bank.x[idx, :, 3] = reg.update(dt, qc[k], dq_hw[k])
            if noise is not None and noise.add(dt, qc[k], dq_hw[k]):
                bank.sv_scale2 = noise_scale(noise.sigma, noise_ref) ** 2
            bank.step(dt, qc[k], dq_hw[k])
        out[:, k] = bank.x[:, :, 1]
        t_last = t[k]
    return out


__all__ = ["KinematicBank", "KinematicFilter", "filter_step_function", "replay_bank", "INIT_SIGMA_ACC_RAD_S2"]
