"""The hardware velocity's lag behind the positions, by a slow causal regression (decision 0054).

Both the hardware velocity and the position differences pass through the same causal low-pass
(``stages`` first-order sections of ``tau_s`` each, on step midpoints), so the filter's own delay
cancels and a reading's age, which moves both alike, cancels too. Then, with x the filtered
position velocity, y the filtered hardware velocity and a their acceleration (below),

    x(t - L') - y(t) = (L - L') a + e    (y(t) = x(t - L), linearised at the last estimate L',
                                           x interpolated in its history),

solved by least squares with exponential forgetting (``memory_s``) over both joints where
|a| > ``min_acc_rad_s2``, and a prior L0 of fixed weight (``prior_samples`` samples at
``prior_acc_rad_s2``) that only sets the start: a few samples of a swing outweigh it. The memory
runs only while there is motion, so a quiet spell keeps the last estimate. Linearising at
L' rather than at 0 removes the first-order bias of a long lag. After a step longer than
``max_step_s`` (a stall) samples are left out until the filters have forgotten it. The
acceleration a is the central difference of y over +-``centre_s`` around a time ``centre_s``
back (the positions' differences carry a reading's age as noise proportional to the speed; as
the regressor that noise would bias the estimate, as the residual it only averages out). The
result is kept in [0, ``max_lag_s``]. Pure Python floats: about 14 us per sample.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence


class LagRegression:
    """``update(dt s, q (2,) rad continuous, dq_hw (2,) rad/s) -> lag s``; ``reset()`` on a gap."""

    def __init__(self, prior_s: float, max_lag_s: float, tau_s: float = 0.006, stages: int = 3,
                 memory_s: float = 4.0, min_acc_rad_s2: float = 50.0,
                 prior_samples: float = 3.0, prior_acc_rad_s2: float = 200.0,
                 centre_s: float = 0.005,
                 max_step_s: float = 0.0075) -> None:
        if not (tau_s > 0 and stages >= 1 and memory_s > 0 and min_acc_rad_s2 > 0
                and prior_samples > 0 and prior_acc_rad_s2 > 0 and centre_s > 0 and max_step_s > 0
                and 0 <= prior_s <= max_lag_s):
            raise ValueError("LagRegression: tau_s, stages, memory_s, min_acc_rad_s2, prior_samples, "
                             "prior_acc_rad_s2, centre_s, max_step_s "
                             f"must be positive and 0 <= prior_s <= max_lag_s (got {prior_s}, "
                             f"{max_lag_s})")
        self.prior_s, self.max_lag_s = float(prior_s), float(max_lag_s)
        self.tau_s, self.stages, self.memory_s = float(tau_s), int(stages), float(memory_s)
        self.min_acc = float(min_acc_rad_s2)
        self.centre_s = float(centre_s)
        self.max_step_s = float(max_step_s)
        self._w0 = float(prior_samples) * float(prior_acc_rad_s2) ** 2
        self.lag_s = self.prior_s
        self._sxy = 0.0
        self._sxx = 0.0
        self.reset()

    def reset(self) -> None:
        """Restart the filters (after a gap or a re-initialisation); the regression is kept."""
        self._q: list[float] | None = None
        self._v: list[float] | None = None
        self._fx: list[list[float]] = []
        self._fy: list[list[float]] = []
        self._t = 0.0                    # time since the reset, s (the step midpoints' clock)
        self._t_long = -math.inf         # end of the last step longer than max_step_s
        # (time, x0, x1, y0, y1) of the filtered velocities, long enough for max_lag_s
        self._hist: deque[tuple[float, float, float, float, float]] = deque(maxlen=96)

    def _at(self, t: float) -> tuple[float, float, float, float, float] | None:
        """The history linearly interpolated at ``t`` (None outside it)."""
        h = self._hist
        for i in range(len(h) - 1, 0, -1):
            t0 = h[i - 1][0]
            if t0 <= t:
                e1, e0 = h[i], h[i - 1]
                if t > e1[0] or e1[0] <= t0:
                    return None
                w = (t - t0) / (e1[0] - t0)
                return tuple(a + w * (b - a) for a, b in zip(e0, e1, strict=True))  # type: ignore[return-value]
        return None

    def update(self, dt: float, q: Sequence[float], dq_hw: Sequence[float]) -> float:
        """One sample ``dt`` s after the last: positions (2,) rad (continuous), hardware
        velocities (2,) rad/s; returns the lag estimate, s."""
        q0, q1 = float(q[0]), float(q[1])
        v0, v1 = float(dq_hw[0]), float(dq_hw[1])
        if self._q is None or not dt > 0.0:
            self._q, self._v = [q0, q1], [v0, v1]
            return self.lag_s
        ux = ((q0 - self._q[0]) / dt, (q1 - self._q[1]) / dt)   # mean velocity over the step
        uy = (0.5 * (v0 + self._v[0]), 0.5 * (v1 + self._v[1]))  # the same midpoint
        self._q, self._v = [q0, q1], [v0, v1]
        if not self._fx:
            self._fx = [list(ux) for _ in range(self.stages)]
            self._fy = [list(uy) for _ in range(self.stages)]
            return self.lag_s
        a = 1.0 - math.exp(-dt / self.tau_s)
        fx, fy = self._fx, self._fy
        for j in range(2):
            ix, iy = ux[j], uy[j]
            for s in range(self.stages):
                fx[s][j] += a * (ix - fx[s][j])
                fy[s][j] += a * (iy - fy[s][j])
                ix, iy = fx[s][j], fy[s][j]
        self._t += dt
        self._hist.append((self._t, fx[-1][0], fx[-1][1], fy[-1][0], fy[-1][1]))
        lag0, c = self.lag_s, self.centre_s
        if dt > self.max_step_s:
            self._t_long = self._t
        tc = self._t - c
        # Nothing from a long step (a stall) until the filters have forgotten it: the reading
        # after a stall can be stale and the next one jump (positions behind a late stamp).
        if tc - lag0 - c <= self._t_long + 10.0 * self.tau_s:
            return self.lag_s
        xa, ya = self._at(tc - lag0), self._at(tc)
        yl, yr = self._at(tc - c), self._hist[-1]
        if xa is None or ya is None or yl is None:
            return self.lag_s
        sxy = sxx = 0.0
        for j in (0, 1):
            acc = (yr[3 + j] - yl[3 + j]) / (2.0 * c)
            if abs(acc) > self.min_acc:
                sxy += acc * (xa[1 + j] - ya[3 + j] + lag0 * acc)    # (L - L') a + L' a = L a
                sxx += acc * acc
        if sxx == 0.0:       # no motion: nothing forgotten, the estimate stays
            return self.lag_s
        f = math.exp(-dt / self.memory_s)
        self._sxy, self._sxx = f * self._sxy + sxy, f * self._sxx + sxx
        sxy, sxx = self._sxy, self._sxx
        lag = (sxy + self._w0 * self.prior_s) / (sxx + self._w0)
        self.lag_s = min(max(lag, 0.0), self.max_lag_s)
        return self.lag_s


__all__ = ["LagRegression"]
