"""Offline evaluation of velocity estimators on recorded CloudPendulum runs (no ROS).

The reference velocity is a zero-phase smoothed derivative of the recorded positions: the
unwrapped angles are interpolated linearly between the *measured* time stamps onto a uniform
1-ms grid (a cubic spline rings across the network gaps and stale samples of the open-loop
sets: it doubled the raw hardware velocity's fast-motion p95 on one chirp), filtered forward
and backward (``filtfilt``) by a 2nd-order 30-Hz Butterworth low-pass, differentiated
(central differences) and sampled back at the recording's time stamps. It uses past and
future samples, so no causal filter can match it.

Recordings: the open-loop sets (free swings, chirps: ``load_recordings``) and the closed-loop
runs ``ctrlrun_*.npz`` (``load_closed_loop``; layout in the data README).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.signal import butter, filtfilt

FAST_RAD_S = 10.0   # "fast motion": |dq_ref| above this (per joint and sample)
SKIP_SAMPLES = 10   # samples dropped at each end of a recording (the filters' start, filtfilt's edge)


@dataclass(frozen=True)
class Recording:
    """One recorded run: t (N,) s, q (N, 2) rad, dq (N, 2) rad/s (hardware), tau (N, 2) N m
    (tau[k] applied after sample k); ``dq_recorded`` (N, 2): the recorded controller's own
    velocity estimate, if any (the spec's filter in the closed-loop runs)."""

    name: str
    group: str
    t: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    tau: np.ndarray
    dq_recorded: np.ndarray | None = None

    @property
    def closed_loop(self) -> bool:
        return self.group == "closed_loop"


def load_recordings(folder: str | Path, groups: tuple[str, ...] = ("free", "exc"),
                    min_samples: int = 200) -> list[Recording]:
    """All runs of the ``.npz`` files in ``folder`` (README layout), elbow torque in tau[:, 1]."""
    out: list[Recording] = []
    for path in sorted(Path(folder).glob("*.npz")):
        with np.load(path) as d:
            if "manifest_json" not in d.files:     # a closed-loop run: load_closed_loop
                continue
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


def load_closed_loop(path: str | Path) -> Recording:
    """A closed-loop run ``ctrlrun_*.npz``: sample i = (sample_time_hist[i], q_hist[i+1],
    dq_hw_hist[i], tau_hist[i]) for i < n_act; ``dq_recorded`` = dq_f_hist (the spec's filter)."""
    path = Path(path)
    with np.load(path) as d:
        n = int(d["n_act"])
        return Recording(path.stem, "closed_loop", np.asarray(d["sample_time_hist"][:n], dtype=float),
                         np.asarray(d["q_hist"][1:n + 1], dtype=float),
                         np.asarray(d["dq_hw_hist"][:n], dtype=float),
                         np.asarray(d["tau_hist"][:n], dtype=float),
                         np.asarray(d["dq_f_hist"][:n], dtype=float))


def load_closed_loop_runs(folder: str | Path) -> list[Recording]:
    """Every ``ctrlrun_*.npz`` in ``folder``."""
    return [load_closed_loop(p) for p in sorted(Path(folder).glob("ctrlrun_*.npz"))]


def reference_velocity(t: np.ndarray, q: np.ndarray, cutoff_hz: float = 30.0, grid_s: float = 0.001,
                       order: int = 2) -> np.ndarray:
    """Zero-phase smoothed derivative of positions, (N, 2) rad/s at the stamps ``t`` (N,) s."""
    qc = np.unwrap(np.asarray(q, dtype=float), axis=0)
    grid = np.arange(t[0], t[-1] + 0.5 * grid_s, grid_s)
    b, a = butter(order, cutoff_hz * 2.0 * grid_s)
    qg = np.column_stack([np.interp(grid, t, qc[:, j]) for j in range(qc.shape[1])])
    qf = filtfilt(b, a, qg, axis=0)
    v = np.gradient(qf, grid_s, axis=0)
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


def velocity_p95(dq: np.ndarray, dq_ref: np.ndarray, skip: int = SKIP_SAMPLES,
                 fast_rad_s: float | None = None) -> float:
    """p95 of |dq - dq_ref| pooled over samples and joints, rad/s (first/last ``skip`` dropped);
    with ``fast_rad_s`` only where |dq_ref| exceeds it (NaN if nowhere)."""
    ref = np.asarray(dq_ref)[skip:-skip]
    e = np.abs(np.asarray(dq)[skip:-skip] - ref)
    if fast_rad_s is not None:
        e = e[np.abs(ref) > fast_rad_s]
        if e.size == 0:
            return float("nan")
    return float(np.percentile(e, 95))


def p95_ratio_interval(dq_a: np.ndarray, dq_b: np.ndarray, dq_ref: np.ndarray, t: np.ndarray,
                       fast_rad_s: float | None = None, skip: int = SKIP_SAMPLES, block_s: float = 0.25,
                       n_boot: int = 1000, level: float = 0.90, seed: int = 0
                       ) -> tuple[float, float, float]:
    """p95 of estimate a's error over p95 of b's (as ``velocity_p95``), with a moving-block
    bootstrap interval at ``level``: (ratio, low, high); NaN where there is no sample.

    Both errors are resampled together in blocks of ``block_s`` s (the errors are correlated
    over a swing), so the interval says whether a row's ranking is more than the p95's own
    sampling noise. Same seed, same interval.
    """
    t = np.asarray(t, dtype=float)
    ref = np.asarray(dq_ref, dtype=float)
    if not (ref.shape == np.shape(dq_a) == np.shape(dq_b) and ref.ndim == 2
            and t.shape == ref.shape[:1]):
        raise ValueError(f"p95_ratio_interval: dq_a {np.shape(dq_a)}, dq_b {np.shape(dq_b)}, "
                         f"dq_ref {ref.shape} must be (N, J) and t {t.shape} (N,)")
    if not (block_s > 0 and n_boot >= 1 and 0 < level < 1):
        raise ValueError("p95_ratio_interval: block_s and n_boot must be positive and level in (0, 1)")
    keep = slice(skip, ref.shape[0] - skip)
    r = ref[keep]
    ea = np.abs(np.asarray(dq_a, dtype=float)[keep] - r)
    eb = np.abs(np.asarray(dq_b, dtype=float)[keep] - r)
    mask = np.ones(r.shape, dtype=bool) if fast_rad_s is None else np.abs(r) > fast_rad_s
    n = r.shape[0]
    if n < 2 or not mask.any():
        return math.nan, math.nan, math.nan

    def ratio(idx: np.ndarray) -> float:
        m = mask[idx]
        if m.sum() < 2:
            return math.nan
        return float(np.percentile(ea[idx][m], 95) / max(np.percentile(eb[idx][m], 95), 1e-12))

    step = float(np.median(np.diff(t)))
    length = int(min(n, max(1, round(block_s / step)))) if step > 0 else n
    rng = np.random.default_rng(seed)
    starts = rng.integers(0, n - length + 1, size=(n_boot, -(-n // length)))
    boots = np.array([ratio((s[:, None] + np.arange(length)).ravel()[:n]) for s in starts])
    boots = boots[np.isfinite(boots)]
    lo, hi = (np.percentile(boots, [50 * (1 - level), 50 * (1 + level)]) if boots.size
              else (math.nan, math.nan))
    return ratio(np.arange(n)), float(lo), float(hi)


def iter_recordings(folder: str | Path, closed_loop: bool = False
                    ) -> Iterator[tuple[Recording, np.ndarray]]:
    """(recording, reference velocity) pairs of every free swing and chirp in ``folder``, then
    (``closed_loop``) of every closed-loop run."""
    for rec in load_recordings(folder) + (load_closed_loop_runs(folder) if closed_loop else []):
        yield rec, reference_velocity(rec.t, rec.q)
