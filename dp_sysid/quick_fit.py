"""Quick identification from a short excitation: inverse-dynamics least squares (no rclpy).

The base-parameter model is linear in its 12 parameters given (q, dq, ddq):
``Y(q, dq, ddq) theta = tau`` (both joint equations; the passive joint's torque is 0).  The
excitation's measured positions are differentiated with a zero-phase Savitzky-Golay filter, so
the fit uses neither the hardware velocity (its noise and lag) nor the estimator; the command is
smoothed by the same filter and shifted by each candidate loop delay (fractional: a held
command acts half a sample late on average) and the delay with the lowest residual wins.
A Gaussian prior around the current model (relative standard deviations per parameter) keeps
the directions the excitation does not see (P2 near q2 = 0, friction of a joint that never
moves) where they were; samples of a joint slower than ``moving_rad_s`` are left out of its
equation, since the smoothed Coulomb term cannot represent sticking.  It takes tens of ms,
which is what makes an identification before the first swing-up affordable
(``dp_nmpc.startup``); the spec's simulation-error fit (``dp_sysid.fit``) stays the offline
identification.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from dp_model import BaseParams
from dp_model.params import EPS_RAD_S, PARAM_NAMES, PRIOR_REL_SD, PRIOR_SD_FLOOR, V0_RAD_S

#: The prior's relative SDs and least SDs (one source: dp_model.params).
DEFAULT_PRIOR_REL_SD = PRIOR_REL_SD
DEFAULT_PRIOR_SD_FLOOR = PRIOR_SD_FLOOR


@dataclass(frozen=True)
class QuickFit:
    """Result of ``fit_inverse_dynamics``."""

    params: BaseParams
    latency_samples: float        # sample -> torque delay that fitted best, samples (1.5: the
                                  # answer acts from the next sample, held; half a sample late on average)
    delay_samples: int            # its measurement-delay part (whole samples)
    residual_nm: float            # RMS torque residual of the fit, N m
    residual_prior_nm: float      # the same for the prior model at that delay, N m
    samples: tuple[int, int]      # equations used per joint (moving samples)
    cpu_s: float
    band_hz: float = 0.0          # the low-pass the equations got (0: none)
    timing_sd_s: float = math.nan  # the readings' timing noise (``timing_noise_sd``; NaN: not measured)


def regressor(q: np.ndarray, dq: np.ndarray, ddq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Y1, Y2), each (n, 12): the joint equations' rows in ``PARAM_NAMES`` order
    (M(q) ddq + h + G + friction = tau of ``dp_model.xdot_expr``)."""
    q1, q2 = q[:, 0], q[:, 1]
    d1, d2 = dq[:, 0], dq[:, 1]
    a1, a2 = ddq[:, 0], ddq[:, 1]
    c2, s2, s12 = np.cos(q2), np.sin(q2), np.sin(q1 + q2)
    z = np.zeros_like(q1)

    def fr(d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return d, np.tanh(d / EPS_RAD_S), d * np.sqrt(d**2 + V0_RAD_S**2)

    v1, c1, e1 = fr(d1)
    v2, cc2, e2 = fr(d2)
    y1 = np.stack([a1, 2 * c2 * a1 + c2 * a2 - s2 * (2 * d1 * d2 + d2**2), a2, np.sin(q1), s12, z,
                   v1, z, c1, z, e1, z], axis=1)
    y2 = np.stack([z, c2 * a1 + s2 * d1**2, a1, z, s12, a2, z, v2, z, cc2, z, e2], axis=1)
    return y1, y2


def _delayed(u: np.ndarray, lat: float) -> np.ndarray:
    k = int(math.floor(lat))
    f = lat - k

    def shift(m: int) -> np.ndarray:
        return u if m == 0 else np.vstack([np.zeros((m, u.shape[1])), u[: len(u) - m]])

    return (1.0 - f) * shift(k) + f * shift(k + 1)


@dataclass
class _Equations:
    """The record on a uniform grid for one measurement delay: filtered signals and masks."""

    dt: float
    y1: np.ndarray
    y2: np.ndarray
    u: np.ndarray
    dq: np.ndarray
    use: np.ndarray               # (n, 2) rows of each joint's equation to use


def _grid_mean(t: np.ndarray, held: np.ndarray, tu: np.ndarray, dt: float) -> np.ndarray:
    """Mean over each grid step [tu_i, tu_i + dt) of the torque ``held`` (n, 2) over each sample
    step [t_k, t_k+1) (the last one held on): exact for a held torque, so jittered sample steps
    put no timing error into it; on an even grid it is the held torque of step i, whichever side
    of a sample rounding puts tu_i (a lookup at tu_i took the step before on most records)."""
    tk = np.append(t, t[-1] + dt)
    area = np.vstack([np.zeros((1, held.shape[1])), np.cumsum(held * np.diff(tk)[:, None], axis=0)])
    ends = np.append(tu, tu[-1] + dt)
    a = np.column_stack([np.interp(ends, tk, area[:, j]) for j in range(held.shape[1])])
    return np.diff(a, axis=0) / dt


def _uniform_grid(t0: float, t1: float, dt: float) -> np.ndarray:
    """t0, t0 + dt, ... up to t1 (to 1e-9 steps), s."""
    return t0 + dt * np.arange(int(math.floor((t1 - t0) / dt + 1e-9)) + 1)


def _away_from_long_steps(x: np.ndarray, t: np.ndarray, dt: float, long_step: float,
                          margin_s: float) -> np.ndarray:
    """Mask of the times ``x`` more than ``margin_s`` from every step of the stamps ``t`` longer
    than ``long_step`` x ``dt``."""
    keep = np.ones(len(x), dtype=bool)
    for k in np.flatnonzero(np.diff(t) > long_step * dt):
        keep &= ~((x > t[k] - margin_s) & (x < t[k + 1] + margin_s))
    return keep


def timing_noise_sd(t_s: np.ndarray, q_rad: np.ndarray, window: int = 21, fast_rad_s: float = 8.0,
                    long_step: float = 2.5) -> tuple[float, int]:
    """(SD s, samples) of the readings' timing errors that their positions imply.

    A reading taken at another time than its stamp (a reading age, decision 0048; stamp jitter)
    is off the smooth trajectory by velocity x that error, for both joints at once (decision
    0050).  Per sample faster than ``fast_rad_s`` (both joints' speed) and away from steps
    longer than ``long_step`` median steps: the error that best explains both joints' offsets
    from a Savitzky-Golay smooth (``window`` samples, order 4); its SD from the median absolute
    deviation.  (NaN, 0) with too few such samples.  On the startup's excitation, exact stamps
    gave at most 0.02 ms (0.12 ms in the Monte Carlo), a reading age ~ U(0, 2.5 ms) 0.64-0.79 ms
    (its SD 0.72 ms), the real closed-loop run 0.92 ms (decision 0051).
    """
    from scipy.interpolate import CubicSpline
    from scipy.signal import savgol_filter

    t = np.asarray(t_s, dtype=float)
    q = np.asarray(q_rad, dtype=float)
    if t.ndim != 1 or q.shape != (len(t), 2):
        raise ValueError(f"timing noise: t_s (n,) and q_rad (n, 2) expected, got {t.shape}, {q.shape}")
    if not (np.isfinite(t).all() and np.isfinite(q).all()) or np.any(np.diff(t) <= 0.0):
        raise ValueError("timing noise: t_s must increase strictly and t_s, q_rad be finite")
    q = np.unwrap(q, axis=0)
    if len(t) < 3 * window:
        return math.nan, 0
    dt = float(np.median(np.diff(t)))
    tu = _uniform_grid(t[0], t[-1], dt)
    smooth = CubicSpline(tu, savgol_filter(CubicSpline(t, q, axis=0)(tu), window, 4, axis=0), axis=0)
    off, vel = q - smooth(t), smooth(t, 1)
    v2 = (vel**2).sum(axis=1)
    use = v2 > fast_rad_s**2
    use[:window] = use[len(t) - window:] = False
    use &= _away_from_long_steps(t, t, dt, long_step, window * dt)
    if use.sum() < 50:
        return math.nan, int(use.sum())
    err = (off * vel).sum(axis=1)[use] / v2[use]
    return float(1.4826 * np.median(np.abs(err - np.median(err)))), int(use.sum())


def narrows_band(timing_sd_s: float, aged_band_hz: float, aged_timing_sd_s: float) -> bool:
    """Whether a record whose readings show ``timing_sd_s`` of timing noise is fitted at
    ``aged_band_hz`` instead of its band (decision 0051; a NaN noise, not measured: no)."""
    return aged_band_hz > 0.0 and timing_sd_s > aged_timing_sd_s


def _equations(t: np.ndarray, q: np.ndarray, u: np.ndarray, delay: int, window: int,
               moving_rad_s: float, long_step: float) -> _Equations:
    """Positions of sample k re-stamped to the time of sample k - ``delay`` (a delay counted in
    samples spans more time across a long step), put on a uniform grid of the median step
    (real sample steps jitter: 2.5 to 50 ms on the CloudPendulum); the command answering sample
    k acts from sample k + 1 on, whatever the step between them.  Equations near a step longer
    than ``long_step`` grid steps are left out."""
    from scipy.interpolate import CubicSpline
    from scipy.signal import savgol_filter

    ts, qd = t[: len(t) - delay], q[delay:]
    dt = float(np.median(np.diff(t)))
    tu = _uniform_grid(ts[0], ts[-1], dt)
    qu = CubicSpline(ts, qd, axis=0)(tu)      # linear interpolation would put kinks into ddq
    held = np.vstack([np.zeros((1, 2)), u[:-1]])
    uu = _grid_mean(t, held, tu, dt)
    # Equations next to a long step are left out: what the record says there is least certain.
    # One missed sample is not long: the spline bridges 5 ms of a swing well below 10 Hz, and a
    # loaded machine misses one in every 10-20 samples, which took 75-98 % of the equations away.
    clean = _away_from_long_steps(tu, t, dt, long_step, (window // 2 + 2) * dt)
    qs = savgol_filter(qu, window, 4, axis=0)
    dq = savgol_filter(qu, window, 4, deriv=1, delta=dt, axis=0)
    ddq = savgol_filter(qu, window, 4, deriv=2, delta=dt, axis=0)
    y1, y2 = regressor(qs, dq, ddq)
    use = (np.abs(dq) > moving_rad_s) & clean[:, None]
    use[:window] = use[len(tu) - window:] = False      # the filter's edge samples are biased
    return _Equations(dt, y1, y2, savgol_filter(uu, window, 4, axis=0), dq, use)


def fit_inverse_dynamics(t_s: np.ndarray, q_rad: np.ndarray, u_nm: np.ndarray, prior: BaseParams, *,
                         prior_rel_sd: dict[str, float] | None = None,
                         prior_sd_floor: dict[str, float] | None = None,
                         delays: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6, 8),
                         lags: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0, 3.0),
                         window: int = 21, moving_rad_s: float = 0.3, sigma_tau_nm: float = 2e-3,
                         band_hz: float = 12.0, delay_gain: float = 0.8,
                         long_step: float = 2.5, aged_band_hz: float = 0.0,
                         aged_timing_sd_s: float = 2.5e-4, measure_timing: bool = False) -> QuickFit:
    """Fit the 12 base parameters to one excitation record.

    t_s (n,) sample times (any spacing), q_rad (n, 2) measured positions (wrapped or not), u_nm
    (n, 2) the command answering each sample.  The loop delay searched: a measurement delay of
    ``delays`` whole samples, and a torque lag of ``lags`` grid steps beyond the held command's
    half step (``latency_samples`` = 1.5 + delay + lag); the least delay and lag are kept unless
    another explains the record with an RMS residual below ``delay_gain`` x theirs.  On an even
    grid both are a shift and only their sum is identified.  ``band_hz`` > 0: every regressor
    column and the torque are then low-passed to that band by the same zero-phase filter (the
    equation stays exact, being linear in the parameters; noise outside the excitation's band
    leaves it).  Equations near a sample step longer than ``long_step`` x the median step are
    left out (decision 0044: a single missed sample is kept).  ``aged_band_hz`` > 0: where the
    readings' timing noise at the delay found (``timing_noise_sd``) exceeds ``aged_timing_sd_s``,
    the equations are low-passed to that band instead (decision 0051); ``measure_timing``: that
    timing noise is measured (``QuickFit.timing_sd_s``) even so.  The prior's SD of a parameter is
    ``prior_rel_sd`` x its value, at least ``prior_sd_floor`` (default
    ``DEFAULT_PRIOR_SD_FLOOR``).  Raises ``ValueError`` naming the field on bad input.
    """
    t = np.asarray(t_s, dtype=float)
    q = np.unwrap(np.asarray(q_rad, dtype=float), axis=0)
    u = np.asarray(u_nm, dtype=float)
    if t.ndim != 1 or q.shape != (len(t), 2) or u.shape != (len(t), 2):
        raise ValueError(f"quick fit: t_s (n,), q_rad (n, 2) and u_nm (n, 2) expected, got "
                         f"{t.shape}, {q.shape}, {u.shape}")
    for name, a in (("t_s", t), ("q_rad", q), ("u_nm", u)):
        if not np.isfinite(a).all():
            raise ValueError(f"quick fit: {name} holds NaN or inf")
    if np.any(np.diff(t) <= 0.0):
        raise ValueError("quick fit: t_s must increase strictly")
    if not long_step > 1.0:
        raise ValueError(f"quick fit: long_step must be > 1 (median steps), got {long_step}")
    if window % 2 == 0 or window < 7:
        raise ValueError(f"quick fit: window must be odd and >= 7, got {window}")
    if len(t) < 3 * window + max(delays):
        raise ValueError(f"quick fit: {len(t)} samples, at least {3 * window + max(delays)} needed")
    cpu0 = time.process_time()
    sd_rel = {**DEFAULT_PRIOR_REL_SD, **(prior_rel_sd or {})}
    th0 = prior.to_vector()
    floor = {**DEFAULT_PRIOR_SD_FLOOR, **(prior_sd_floor or {})}
    # A relative SD around a prior near zero would pin the parameter there (cell 203's b2 is
    # 1e-6 N m s/rad; cell 202's 1.3e-4): its absolute floor lets the data move it (decision 0037).
    sd = np.maximum(np.abs(th0) * np.array([sd_rel[n] for n in PARAM_NAMES]),
                    np.array([max(floor.get(n, 0.0), 1e-12) for n in PARAM_NAMES]))

    def rows(e: _Equations, y1: np.ndarray, y2: np.ndarray, ud: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        m1, m2 = e.use[:, 0], e.use[:, 1]
        return np.vstack([y1[m1], y2[m2]]), np.concatenate([ud[m1, 0], ud[m2, 1]])

    def solve(y: np.ndarray, tau: np.ndarray, sigma: float) -> np.ndarray:
        a = np.vstack([y / sigma, np.diag(1.0 / sd)])
        return np.linalg.lstsq(a, np.concatenate([tau / sigma, th0 / sd]), rcond=None)[0]

    def rms(y: np.ndarray, tau: np.ndarray, th: np.ndarray) -> float:
        return float(np.sqrt(np.mean((y @ th - tau) ** 2))) if len(tau) else math.inf

    # The delay: on the unfiltered equations, whose timing is sharpest.
    best: tuple[float, int, float, _Equations] | None = None
    for m in delays:
        e = _equations(t, q, u, int(m), window, moving_rad_s, long_step)
        for lag in lags:
            y, tau = rows(e, e.y1, e.y2, _delayed(e.u, 0.5 + lag))
            r = rms(y, tau, solve(y, tau, sigma_tau_nm))
            if best is None or r < best[0]:
                best = (r, int(m), float(lag), e)
    assert best is not None
    r_best, m, lag, e = best
    m0 = min(delays, key=abs)
    e0 = e if m == m0 else _equations(t, q, u, int(m0), window, moving_rad_s, long_step)
    y, tau = rows(e0, e0.y1, e0.y2, _delayed(e0.u, 0.5 + min(lags)))
    if not r_best < delay_gain * rms(y, tau, solve(y, tau, sigma_tau_nm)):
        # Noise shifts the best delay at random: a delay must explain clearly more than none.
        m, lag, e = int(m0), float(min(lags)), e0
    y1, y2, ud = e.y1, e.y2, _delayed(e.u, 0.5 + lag)
    timing_sd = math.nan
    if aged_band_hz > 0.0 or measure_timing:
        timing_sd = timing_noise_sd(t[: len(t) - m], q[m:], window, long_step=long_step)[0]
        if narrows_band(timing_sd, aged_band_hz, aged_timing_sd_s):
            band_hz = aged_band_hz
    corr = 1.0
    if band_hz > 0.0:
        from scipy.signal import butter, filtfilt

        if not band_hz < 0.5 / e.dt:
            raise ValueError(f"quick fit: band_hz {band_hz} must be below half the sample rate")
        bb, aa = butter(4, 2.0 * band_hz * e.dt)
        # Only the rows between the Savitzky-Golay edges: in motion an edge row is off by up to
        # 0.2 N m (the record after the delay probe starts mid-swing) and the low-pass would
        # spread that over the rows used; then its own settling, half a band period, is left out.
        inner = slice(window, len(e.use) - window)
        y1, y2, ud = (filtfilt(bb, aa, a[inner], axis=0) for a in (y1, y2, ud))
        e = dataclasses.replace(e, use=e.use[inner].copy())
        settle = int(math.ceil(0.5 / (band_hz * e.dt)))
        e.use[:settle] = e.use[len(e.use) - settle:] = False
        corr = 0.5 / (band_hz * e.dt)        # grid samples per independent one after the filter
    if not e.use.any():
        raise ValueError(f"quick fit: no usable equations in {len(t)} samples (none faster than "
                         f"moving_rad_s {moving_rad_s:g} rad/s away from the filters' edges and "
                         f"long steps)")
    y, tau = rows(e, y1, y2, ud)
    th = solve(y, tau, sigma_tau_nm)
    # Weigh the data by what they leave unexplained (torque noise, unmodelled effects), counted
    # per independent sample, so that noisy data move the prior less.
    sigma = max(sigma_tau_nm, rms(y, tau, th) * math.sqrt(corr))
    th = solve(y, tau, sigma)
    r, r0 = rms(y, tau, th), rms(y, tau, th0)
    # A fitted parameter must stay physical; the prior's value where the data push it below zero.
    th = np.where(th > 0.0, th, np.maximum(th0, 0.0))
    return QuickFit(BaseParams.from_vector(th), 1.5 + m + lag, m, r, r0,
                    (int(e.use[:, 0].sum()), int(e.use[:, 1].sum())), time.process_time() - cpu0,
                    float(band_hz), timing_sd)


__all__ = ["DEFAULT_PRIOR_REL_SD", "DEFAULT_PRIOR_SD_FLOOR", "QuickFit", "fit_inverse_dynamics",
           "narrows_band", "regressor", "timing_noise_sd"]
