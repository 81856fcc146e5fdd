"""Model-light Kalman filter of each joint's angle, velocity and acceleration (no ROS, no model).

Per joint, state [q, dq, ddq] with white jerk of spectral density ``sigma_jerk**2``
(continuous-time; the exact discretisation over each *measured* step). Measurements: the
unwrapped position, SD ``sigma_q`` plus ``sigma_t * |dq|`` (a sample-time error of
``sigma_t`` s shifts the position by dq * sigma_t), and the hardware velocity modelled as
lagging by ``lag`` s: dq_hw = dq - lag * ddq, SD ``sigma_dq_hw``. The applied torque is not
used, so a torque timing error cannot affect it; the lag is compensated with the acceleration
the filter estimates from the positions and the hardware velocity themselves.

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
    """C kinematic filters on two joints. Settings are (C,) arrays (or scalars)."""

    def __init__(self, sigma_jerk, sigma_q, sigma_t, sigma_dq_hw, lag, gate: float = 8.0,
                 reset_rad: float = 0.5, lag_rate=0.0, sigma_lag0=0.0,
                 max_lag_s: float = 0.01) -> None:
        arrs = np.broadcast_arrays(*(np.atleast_1d(np.asarray(v, dtype=float)) for v in
                                     (sigma_jerk, sigma_q, sigma_t, sigma_dq_hw, lag, lag_rate,
                                      sigma_lag0)))
        self.sj2, sq, self.st, sv, lag0, lr, sl0 = (a.copy() for a in arrs)
        self.sj2 = self.sj2**2
        self.sq2, self.sv2, self.sl2 = sq**2, sv**2, lr**2
        self.C = lag0.size
        self.gate, self.reset_rad = float(gate), float(reset_rad)
        self.max_lag_s = float(max_lag_s)
        # state per joint [q, dq, ddq, lag]: the lag is a constant (P = 0, lag_rate = 0) or a
        # random walk estimated from the data (sigma_lag0, lag_rate > 0)
        self.x = np.zeros((self.C, 2, 4))
        self.P = np.zeros((self.C, 2, 4, 4))
        self.x[:, :, 3] = lag0[:, None]
        self.P[:, :, 3, 3] = (sl0**2)[:, None]
        self.sv_scale2 = np.ones(2)   # per joint: factor on sigma_dq_hw**2 (measured noise level)
        self.gated = np.zeros((self.C, 2), dtype=bool)   # last step: position not used
        self.resets = np.zeros((self.C, 2), dtype=bool)  # last step: re-initialised

    def init(self, q: np.ndarray, dq_hw: np.ndarray, mask: np.ndarray | None = None) -> None:
        """(Re-)initialise from a sample: q (2,) rad, dq_hw (2,) rad/s; ``mask`` (C, 2) or all."""
        m = np.ones((self.C, 2), dtype=bool) if mask is None else mask
        x0 = self.x.copy()                    # the lag estimate and its variance are kept
        x0[:, :, 0] = q
        x0[:, :, 1] = dq_hw
        x0[:, :, 2] = 0.0
        P0 = np.zeros((self.C, 2, 4, 4))
        P0[:, :, 0, 0] = self.sq2[:, None]
        P0[:, :, 1, 1] = self.sv2[:, None]
        P0[:, :, 2, 2] = INIT_SIGMA_ACC_RAD_S2**2
        P0[:, :, 3, 3] = self.P[:, :, 3, 3]
        self.x[m] = x0[m]
        self.P[m] = P0[m]

    def step(self, dt: float, q: np.ndarray, dq_hw: np.ndarray) -> np.ndarray:
        """Predict over ``dt`` > 0 s and correct with q (2,) rad (continuous), dq_hw (2,) rad/s;
        returns the velocity estimates (C, 2) rad/s."""
        F = np.array([[1.0, dt, 0.5 * dt * dt, 0.0], [0.0, 1.0, dt, 0.0], [0.0, 0.0, 1.0, 0.0],
                      [0.0, 0.0, 0.0, 1.0]])
        Qb = np.array([[dt**5 / 20, dt**4 / 8, dt**3 / 6, 0.0],
                       [dt**4 / 8, dt**3 / 3, dt**2 / 2, 0.0],
                       [dt**3 / 6, dt**2 / 2, dt, 0.0],
                       [0.0, 0.0, 0.0, 0.0]])
        x = self.x @ F.T
        P = F @ self.P @ F.T + self.sj2[:, None, None, None] * Qb
        P[..., 3, 3] += self.sl2[:, None] * dt
        R = np.zeros((self.C, 2, 2, 2))
        R[..., 0, 0] = self.sq2[:, None] + (self.st[:, None] * x[:, :, 1]) ** 2
        R[..., 1, 1] = self.sv2[:, None] * self.sv_scale2[None, :]
        # h(x) = [q, dq - lag * ddq], linearised at the prediction
        H = np.zeros((self.C, 2, 2, 4))
        H[..., 0, 0] = 1.0
        H[..., 1, 1] = 1.0
        H[..., 1, 2] = -x[..., 3]
        H[..., 1, 3] = -x[..., 2]
        Ht = np.swapaxes(H, -1, -2)
        z = np.stack([q, dq_hw], axis=-1)                       # (2 joints, 2)
        zp = np.stack([x[..., 0], x[..., 1] - x[..., 3] * x[..., 2]], axis=-1)
        innov = z - zp
        HPHt = H @ P @ Ht
        S = HPHt + R
        self.gated = np.abs(innov[..., 0]) > self.gate * np.sqrt(S[..., 0, 0])
        if self.gated.any():
            S[..., 0, 0] = np.where(self.gated, HPHt[..., 0, 0] + _IGNORE_VAR, S[..., 0, 0])
        K = P @ Ht @ np.linalg.inv(S)
        self.x = x + np.einsum("cjnm,cjm->cjn", K, innov)
        self.P = P - K @ H @ P
        out = (self.x[..., 3] < 0.0) | (self.x[..., 3] > self.max_lag_s)
        if out.any():                     # kept in range, decoupled from the state there
            self.x[..., 3] = np.clip(self.x[..., 3], 0.0, self.max_lag_s)
            self.P[out, 3, :3] = 0.0
            self.P[out, :3, 3] = 0.0
        self.resets = np.abs(innov[..., 0]) > self.reset_rad
        if self.resets.any():
            self.init(q, dq_hw, self.resets)
        return self.x[:, :, 1]


@cache
def filter_step_function() -> ca.Function:
    """``KinematicBank.step`` of one filter as a CasADi function: (x (8,) [q, dq, ddq, lag] per
    joint, P (32,) each joint's 4x4 row-major, dt, z (4,) [q0, dq_hw0, q1, dq_hw1], s (6,)
    [sigma_jerk**2, sigma_q**2, sigma_t, lag_rate**2, gate, max_lag], sv2 (2,) the hardware
    velocity's variance per joint) -> (x+, P+, gated (2,), position innovation (2,))."""
    x, P, dt = ca.SX.sym("x", 8), ca.SX.sym("P", 32), ca.SX.sym("dt")
    z, s, sv2 = ca.SX.sym("z", 4), ca.SX.sym("s", 6), ca.SX.sym("sv2", 2)
    sj2, sq2, st, sl2, gate, max_lag = (s[i] for i in range(6))
    F = ca.SX([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    F[0, 1], F[0, 2], F[1, 2] = dt, 0.5 * dt * dt, dt
    Qb = ca.SX.zeros(4, 4)
    for (i, j), v in {(0, 0): dt**5 / 20, (0, 1): dt**4 / 8, (0, 2): dt**3 / 6, (1, 1): dt**3 / 3,
                      (1, 2): dt**2 / 2, (2, 2): dt}.items():
        Qb[i, j] = Qb[j, i] = v
    xs, Ps, gated, innov_q = [], [], [], []
    for j in range(2):
        xp = F @ x[4 * j:4 * j + 4]
        Pp = F @ ca.reshape(P[16 * j:16 * j + 16], 4, 4).T @ F.T + sj2 * Qb
        Pp[3, 3] += sl2 * dt
        H = ca.SX.zeros(2, 4)
        H[0, 0], H[1, 1], H[1, 2], H[1, 3] = 1, 1, -xp[3], -xp[2]
        innov = ca.vertcat(z[2 * j] - xp[0], z[2 * j + 1] - (xp[1] - xp[3] * xp[2]))
        HPHt = H @ Pp @ H.T
        S = HPHt + ca.diag(ca.vertcat(sq2 + (st * xp[1]) ** 2, sv2[j]))
        g = ca.fabs(innov[0]) > gate * ca.sqrt(S[0, 0])
        S[0, 0] = ca.if_else(g, HPHt[0, 0] + _IGNORE_VAR, S[0, 0])
        K = Pp @ H.T @ ca.inv(S)
        xn = xp + K @ innov
        Pn = Pp - K @ H @ Pp
        out = ca.logic_or(xn[3] < 0, xn[3] > max_lag)      # kept in range, decoupled from the state
        xn[3] = ca.fmin(ca.fmax(xn[3], 0), max_lag)
        for i in range(3):
            Pn[3, i] = ca.if_else(out, 0, Pn[3, i])
            Pn[i, 3] = ca.if_else(out, 0, Pn[i, 3])
        xs.append(xn)
        Ps.append(ca.reshape(Pn.T, 16, 1))
        gated.append(g)
        innov_q.append(innov[0])
    return ca.Function("kinematic_step", [x, P, dt, z, s, sv2],
                       [ca.vertcat(*xs), ca.vertcat(*Ps), ca.vertcat(*gated), ca.vertcat(*innov_q)],
                       ["x", "P", "dt", "z", "s", "sv2"], ["x_next", "P_next", "gated", "innov_q"])


class KinematicFilter(KinematicBank):
    """One kinematic filter (C = 1) whose step is ``filter_step_function``: the bank's
    attributes (``x`` (1, 2, 4), ``P`` (1, 2, 4, 4), ``gated``, ``resets``, ``sv_scale2``) and
    ``init``, with ``step`` on preallocated buffers.  Settings are scalars."""

    def __init__(self, *args, step_function: ca.Function | None = None, **kwargs) -> None:
        """``KinematicBank``'s arguments; ``step_function``: ``filter_step_function()``
        compiled (default: the CasADi function itself)."""
        super().__init__(*args, **kwargs)
        if self.C != 1:
            raise ValueError(f"KinematicFilter: one filter, got {self.C} settings")
        self._fn = fn = BufferedFunction(step_function or filter_step_function())
        fn.input("s")[...] = [self.sj2[0], self.sq2[0], self.st[0], self.sl2[0], self.gate, self.max_lag_s]
        self._x_in, self._P_in = fn.input("x"), fn.input("P")
        self._dt, self._z, self._sv2 = fn.input("dt"), fn.input("z"), fn.input("sv2")
        self._x_out, self._P_out = fn.output("x_next"), fn.output("P_next")
        self._g, self._iq = fn.output("gated"), fn.output("innov_q")

    def step(self, dt: float, q: np.ndarray, dq_hw: np.ndarray) -> np.ndarray:
        self._x_in[...] = self.x.reshape(8)
        self._P_in[...] = self.P.reshape(32)
        self._dt[0] = dt
        z = self._z
        z[0], z[1], z[2], z[3] = q[0], dq_hw[0], q[1], dq_hw[1]
        self._sv2[...] = self.sv2[0] * self.sv_scale2
        self._fn()
        self.x = self._x_out.reshape(1, 2, 4).copy()
        self.P = self._P_out.reshape(1, 2, 4, 4).copy()
        self.gated = self._g.reshape(1, 2) > 0.5
        self.resets = np.abs(self._iq.reshape(1, 2)) > self.reset_rad
        if self.resets.any():
            self.init(q, dq_hw, self.resets)
        return self.x[:, :, 1]


def replay_bank(bank: KinematicBank, t: np.ndarray, q: np.ndarray, dq_hw: np.ndarray,
                gap_s: float, noise: NoiseMonitor | None = None,
                noise_ref: Sequence[float] = (1.0, 1.0)) -> np.ndarray:
    """Velocity estimates (C, N, 2) of ``bank`` on a recording (t (N,) s, q (N, 2) rad unwrapped
    or not, dq_hw (N, 2) rad/s), with ``VelocityEstimator``'s handling of repeated samples
    (estimate unchanged) and gaps longer than ``gap_s`` (re-initialised); with ``noise``, its
    widening of the hardware velocity's SD by the measured noise over ``noise_ref``."""
    qc = np.unwrap(np.asarray(q, dtype=float), axis=0)
    out = np.empty((bank.C, t.size, 2))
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
            if noise is not None:
                noise.restart(qc[k], dq_hw[k])
        else:
            if noise is not None and noise.add(dt, qc[k], dq_hw[k]):
                bank.sv_scale2 = noise_scale(noise.sigma, noise_ref) ** 2
            bank.step(dt, qc[k], dq_hw[k])
        out[:, k] = bank.x[:, :, 1]
        t_last = t[k]
    return out


__all__ = ["KinematicBank", "KinematicFilter", "filter_step_function", "replay_bank", "INIT_SIGMA_ACC_RAD_S2"]
