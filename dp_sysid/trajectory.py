"""A measured trajectory (samples, hardware velocity, applied torque) and its checks."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


class SysidError(ValueError):
    """Bad identification input: the message names the file, topic or field at fault."""


@dataclass
class Trajectory:
    """One identification trajectory on the measured time base.

    t (N,) s sample times; q (N, 2) rad joint angles as the hardware reports them (shoulder
    from hanging, elbow relative); dq (N, 2) rad/s hardware velocity; tau (N, 2) N m, where
    tau[k] is the torque applied during step k (from t[k] to t[k+1]); the last row is unused.
    ``meta``: name, key, label, group, aborted, source (file) and anything else recorded.
    """

    t: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    tau: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return str(self.meta.get("name") or self.meta.get("label") or self.meta.get("key") or "?")

    @property
    def n_samples(self) -> int:
        return int(self.t.shape[0])

    @property
    def n_transitions(self) -> int:
        return max(self.n_samples - 1, 0)

    @property
    def dt(self) -> np.ndarray:
        """Measured step lengths (N-1,) s."""
        return np.diff(self.t)

    @property
    def x(self) -> np.ndarray:
        """Measured states (N, 4): [q1, q2, dq1, dq2]."""
        return np.hstack([self.q, self.dq])

    @property
    def aborted(self) -> bool:
        return bool(self.meta.get("aborted", False))

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0]) if self.n_samples else 0.0

    def velocity_lag_corrected(self, lag_s: float) -> Trajectory:
        """Hardware velocities advanced by ``lag_s`` (the measured dq lags the true one): dq at
        t[k] interpolated between the samples k and k+1 at t[k] + lag_s (last sample kept)."""
        if lag_s <= 0 or self.n_samples < 2:
            return self
        w = np.minimum(lag_s / self.dt, 1.0)[:, None]
        dq = self.dq.copy()
        dq[:-1] = (1.0 - w) * self.dq[:-1] + w * self.dq[1:]
        return Trajectory(self.t, self.q, dq, self.tau, {**self.meta, "velocity_lag_s": lag_s})

    def truncated(self, n: int) -> Trajectory:
        """The first ``n`` samples."""
        return Trajectory(self.t[:n].copy(), self.q[:n].copy(), self.dq[:n].copy(),
                          self.tau[:n].copy(), dict(self.meta))


def check_trajectory(traj: Trajectory, source: str, min_transitions: int = 1) -> Trajectory:
    """Shapes, finiteness and time order; SysidError naming ``source`` and the field."""
    n = traj.t.shape[0] if traj.t.ndim == 1 else -1
    if n < 0:
        raise SysidError(f"{source}: field 't' must be 1-D, got shape {traj.t.shape}")
    for name in ("q", "dq", "tau"):
        a = getattr(traj, name)
        if a.shape != (n, 2):
            raise SysidError(f"{source}: field '{name}' has shape {a.shape}, expected ({n}, 2)")
    for name in ("t", "q", "dq", "tau"):
        a = getattr(traj, name)
        bad = ~np.isfinite(a)
        if bad.any():
            k = int(np.argwhere(bad)[0][0])
            raise SysidError(f"{source}: field '{name}' has {int(bad.sum())} NaN/inf value(s), "
                             f"first at sample {k} (t = {traj.t[k] if k < n else '?'})")
    if n >= 2 and np.any(np.diff(traj.t) <= 0):
        k = int(np.argwhere(np.diff(traj.t) <= 0)[0][0])
        raise SysidError(f"{source}: field 't' is not strictly increasing at sample {k + 1} "
                         f"({traj.t[k]:.6f} -> {traj.t[k + 1]:.6f} s)")
    if n - 1 < min_transitions:
        raise SysidError(f"{source}: trajectory '{traj.name}' has {max(n - 1, 0)} transitions, "
                         f"too short for one window of {min_transitions} steps")
    return traj
