"""Offline evaluation of velocity estimators on recorded CloudPendulum runs (no ROS).

The reference velocity is a zero-phase smoothed derivative of the recorded positions: the
unwrapped angles are interpolated by a cubic spline through the *measured* time stamps onto a
uniform grid, differentiated by a centred Savitzky-Golay filter, and sampled back at the
recording's time stamps. It uses past and future samples, so no causal filter can match it.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.signal import savgol_filter


@dataclass(frozen=True)
class Recording:
    """One recorded run: t (N,) s, q (N, 2) rad, dq (N, 2) rad/s (hardware), tau (N, 2) N m."""

    name: str
    group: str
    t: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    tau: np.ndarray


def load_recordings(folder: str | Path, groups: tuple[str, ...] = ("free", "exc"),
                    min_samples: int = 200) -> list[Recording]:
    """All runs of the ``.npz`` files in ``folder`` (README layout), elbow torque in tau[:, 1]."""
    out: list[Recording] = []
    for path in sorted(Path(folder).glob("*.npz")):
        with np.load(path) as d:
            for entry in json.loads(str(d["manifest_json"])):
                key = entry["key"]
                if entry.get("group") not in groups:
                    continue
                t = np.asarray(d[f"{key}_t"], dtype=float)
                if t.size < min_samples:
                    continue
                tau = np.zeros((t.size, 2))
                tau[:, 1] = d[f"{key}_u"]
                out.append(Recording(f"{path.stem}:{entry.get('label', key)}", entry["group"], t,
                                     np.asarray(d[f"{key}_q"], dtype=float),
                                     np.asarray(d[f"{key}_dq"], dtype=float), tau))
    return out


def reference_velocity(t: np.ndarray, q: np.ndarray, grid_s: float = 0.001,
                       window_s: float = 0.025, polyorder: int = 3) -> np.ndarray:
    """Zero-phase smoothed derivative of positions, (N, 2) rad/s at the stamps ``t`` (N,) s."""
    qc = np.unwrap(np.asarray(q, dtype=float), axis=0)
    spline = CubicSpline(t, qc, axis=0)
    grid = np.arange(t[0], t[-1] + 0.5 * grid_s, grid_s)
    win = int(round(window_s / grid_s)) | 1
    v = savgol_filter(spline(grid), win, polyorder, deriv=1, delta=grid_s, axis=0, mode="interp")
    return np.column_stack([np.interp(t, grid, v[:, j]) for j in range(qc.shape[1])])


def replay(estimator, rec: Recording) -> tuple[np.ndarray, np.ndarray, float]:
    """Feed a recording through ``estimator.update``: (q (N, 2), dq (N, 2), mean s per update).

    The torque passed with sample k is the one applied before it (sample k - 1's command).
    """
    n = rec.t.size
    q_out = np.empty((n, 2))
    dq_out = np.empty((n, 2))
    tau_prev = np.zeros(2)
    t0 = time.perf_counter()
    for k in range(n):
        q_out[k], dq_out[k] = estimator.update(rec.t[k], rec.q[k], rec.dq[k], tau_prev)
        tau_prev = rec.tau[k]
    return q_out, dq_out, (time.perf_counter() - t0) / n


def velocity_p95(dq: np.ndarray, dq_ref: np.ndarray, skip: int = 10) -> float:
    """p95 of |dq - dq_ref| pooled over samples and joints, rad/s (first/last ``skip`` dropped)."""
    e = np.abs(np.asarray(dq)[skip:-skip] - np.asarray(dq_ref)[skip:-skip])
    return float(np.percentile(e, 95))


def iter_recordings(folder: str | Path) -> Iterator[tuple[Recording, np.ndarray]]:
    """(recording, reference velocity) pairs of every free swing and chirp in ``folder``."""
    for rec in load_recordings(folder):
        yield rec, reference_velocity(rec.t, rec.q)
