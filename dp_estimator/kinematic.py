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
(leading axis C): the estimator uses C = 1, the tuning (``dp_estimator.tuning``) a whole grid
at once, so the scored filter and the shipped one are the same code.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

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


__all__ = ["KinematicBank", "replay_bank", "INIT_SIGMA_ACC_RAD_S2"]
