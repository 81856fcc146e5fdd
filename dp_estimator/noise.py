"""The hardware velocity's white noise, measured online (no ROS, no model).

The estimator's measurement SDs were chosen on recordings whose hardware velocity had a given
noise (cell 202: about 0.05 rad/s on the shoulder, 0.3 on the elbow, ``NoiseMonitor`` on the
open-loop sets). A sensor k times noisier than that (another cell, a worn encoder, the
robustness grid's velocity-noise family) widens them k times, so the filters lean on the
positions instead of passing the noise on: docs/decisions/0023-measured-velocity-noise.md.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from collections.abc import Sequence

import numpy as np


class NoiseMonitor:
    """White-noise SD of a measured velocity (2 joints), from its second differences in slow motion.

    Per step and joint the second divided difference of the velocity, normalised so that white
    noise of SD sigma gives SD sigma for any pair of step lengths (a ramp gives 0). Only steps
    where the positions' own difference quotient stayed below ``slow`` count: a swing's jerks
    are not noise (on the real cell-202 run the shoulder's figure rose from 0.04 to 0.09 rad/s
    during the swing-up with a 3-rad/s threshold), and judging the speed by the noisy velocity
    would pick the quiet samples of a noisy sensor. sigma is 1.4826 x the median of the
    magnitudes over the joint's last ``window`` such steps, updated every ``every`` steps.
    """

    def __init__(self, window: int = 800, every: int = 20, min_steps: int = 100,
                 slow: float = 0.5) -> None:
        self._d2 = [deque(maxlen=int(window)) for _ in range(2)]
        # the same windows kept sorted: the median is read off, not recomputed (np.median of
        # 800 values took up to 0.5 ms every ``every`` samples inside the control loop)
        self._sorted: list[list[float]] = [[], []]
        self._every, self._min, self._slow = int(every), int(min(min_steps, window)), float(slow)
        self.sigma = np.full(2, np.nan)
        # per joint, as floats: this runs in the control loop (numpy on 2-vectors cost ~15 us)
        self._v: list[float] | None = None
        self._dv: list[float] | None = None
        self._q = [0.0, 0.0]
        self._was_slow = [False, False]
        self._h = 0.0
        self._n = 0

    def restart(self, q: np.ndarray, v: np.ndarray) -> None:
        """Start afresh at position ``q`` (2,) rad (continuous) and velocity ``v`` (2,) (first
        sample, a gap); keeps the windows."""
        self._q, self._v, self._dv = [float(q[0]), float(q[1])], [float(v[0]), float(v[1])], None
        self._was_slow = [False, False]

    def add(self, h: float, q: np.ndarray, v: np.ndarray) -> bool:
        """Add a sample (position ``q`` (2,) rad continuous, velocity ``v`` (2,)) after a step of
        ``h`` > 0 s; True when ``sigma`` was updated."""
        q = [float(q[0]), float(q[1])]
        v = [float(v[0]), float(v[1])]
        slow = [abs(q[j] - self._q[j]) < self._slow * h for j in range(2)]
        if self._v is not None:
            dv = [v[0] - self._v[0], v[1] - self._v[1]]
            if self._dv is not None:
                r = h / self._h
                norm = math.sqrt(1.0 + (1.0 + r) ** 2 + r * r)
                for j in range(2):
                    if slow[j] and self._was_slow[j]:
                        self._push(j, abs((dv[j] - r * self._dv[j]) / norm))
                self._n += 1
            self._dv = dv
        self._q, self._v, self._h, self._was_slow = q, v, h, slow
        if self._n < self._every:
            return False
        self._n = 0
        for j in range(2):
            if len(self._d2[j]) >= self._min:
                self.sigma[j] = 1.4826 * _median_sorted(self._sorted[j])
        return True

    def _push(self, j: int, value: float) -> None:
        if not math.isfinite(value):
            return                                          # never a noise figure
        win, srt = self._d2[j], self._sorted[j]
        if len(win) == win.maxlen:
            del srt[bisect.bisect_left(srt, win[0])]       # the value the deque drops now
        win.append(value)
        bisect.insort(srt, value)


def _median_sorted(values: list[float]) -> float:
    """The median of sorted ``values`` as ``np.median`` computes it (mean of the middle two)."""
    n = len(values)
    m = n // 2
    return values[m] if n % 2 else (values[m - 1] + values[m]) / 2.0


def noise_scale(sigma: np.ndarray, ref: Sequence[float]) -> np.ndarray:
    """(2,) factor on the hardware velocity's measurement SDs: measured noise over ``ref``,
    at least 1 (1 while nothing is measured)."""
    if not np.all(np.isfinite(sigma)):
        return np.ones(2)
    return np.maximum(1.0, np.asarray(sigma, dtype=float) / np.asarray(ref, dtype=float))


__all__ = ["NoiseMonitor", "noise_scale"]
