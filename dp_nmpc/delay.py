"""Measurement delay: identified from the excitation's command -> effort record, predicted away.

A sample whose values are m periods old (a transport delay of the whole measurement: position,
velocity and effort alike) leaves the model fit untouched (effort and motion stay aligned), but
the command -> effort relation shows it: the effort reported with sample k is the torque applied
over the period before it, i.e. the response to the command answering sample ``k - 2 - m``
(``NOMINAL_SHIFT`` = 2 with the platform's one period of command latency).  A first-order torque
lag T (the motor's step response) also delays that response; at the excitation's frequencies it
looks much like a delay of T, but it lowers the response's amplitude and smooths it, which a
delay does not.  ``estimate_transport`` therefore fits both, a whole-sample shift and a time
constant, by least squares on the open-loop record (the command is known exactly and does not
react to the noise), and returns the shortest shift beyond the nominal one that the record
supports: the measurement delay in samples (a torque lag taken for a delay would be predicted
away wrongly; under noise the two trade at about one sample per period of lag).
``StatePredictor`` rolls the model forward over that many periods with the commands that acted
in them, so the controller sees the state of now (a Smith predictor on the state;
docs/decisions/0026-measurement-delay-compensation.md).  ``LagCompensator`` leads the commands
by the identified torque lag (decision 0033).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dp_model import BaseParams
from dp_model.dynamics import BufferedFunction, multi_step_function, params_vector, stable_rk4_substeps

#: effort of sample k = response to the command answering sample k - 2 (no measurement delay)
NOMINAL_SHIFT = 2
#: a sample step up to this many median steps counts as regular in ``estimate_transport``
REGULAR_STEP = 1.5
#: torque time constants tried, s (0 = no lag)
LAG_GRID_S: tuple[float, ...] = tuple(0.0025 * i for i in range(13))


def lag_coefficients(tau_s: float, period_s: float) -> tuple[float, float]:
    """(a, c) of ``lag_response``'s recursion for time constant ``tau_s`` > 0: per period
    out = u + (y - u) c, then y = u + (y - u) a."""
    a = math.exp(-period_s / tau_s)
    return a, (tau_s / period_s) * (1.0 - a)


class LagResponses:
    """``lag_response`` of a command sequence for every lag of a grid, one sample at a time, with
    the same arithmetic (so the same values bit for bit): the startup's delay probe then needs
    no pass over the record in the loop (decision 0060)."""

    def __init__(self, lags_s: Sequence[float], period_s: float) -> None:
        self._coef = [lag_coefficients(float(t), period_s) if t > 0 else None for t in lags_s]
        self._y = [0.0] * len(self._coef)
        self._out: list[list[float]] = [[] for _ in self._coef]

    def append(self, u: float) -> None:
        for j, ac in enumerate(self._coef):
            if ac is None:
                self._out[j].append(u)
                continue
            a, c = ac
            y = self._y[j]
            self._out[j].append(u + (y - u) * c)
            self._y[j] = u + (y - u) * a

    def array(self) -> np.ndarray:
        """(n lags, n samples) so far."""
        return np.array(self._out, dtype=float).reshape(len(self._out), -1)


def lag_response(u: np.ndarray, tau_s: float, period_s: float) -> np.ndarray:
    """The mean torque over each period of a first-order lag (time constant ``tau_s``) driven by
    the piecewise-constant command ``u`` (n,), from rest; ``tau_s`` 0: ``u`` itself."""
    u = np.asarray(u, dtype=float)
    if tau_s <= 0:
        return u.copy()
    a, c = lag_coefficients(tau_s, period_s)
    y, out = 0.0, np.empty_like(u)
    for k, uk in enumerate(u):
        out[k] = uk + (y - uk) * c
        y = uk + (y - uk) * a
    return out


@dataclass(frozen=True)
class Transport:
    """Result of ``estimate_transport`` (shift in samples; RMS in N m)."""

    delay_samples: int           # measurement delay beyond the nominal shift (>= 0)
    shift_samples: int           # fitted command -> effort shift
    lag_s: float                 # fitted torque time constant
    rms_nm: float                # residual of the best fit
    rms_nominal_nm: float        # residual with the nominal shift (best lag)
    signal_rms_nm: float         # RMS of the effort compared

    def as_record(self) -> dict[str, float | int]:
        return {"measurement_delay_samples": self.delay_samples, "effort_shift_samples": self.shift_samples,
                "torque_lag_s": self.lag_s, "effort_rms_nm": self.rms_nm,
                "effort_rms_nominal_nm": self.rms_nominal_nm, "effort_signal_rms_nm": self.signal_rms_nm}


def estimate_transport(u: np.ndarray, effort: np.ndarray, period_s: float, max_delay: int = 10,
                       lags_s: Sequence[float] = LAG_GRID_S, t_s: np.ndarray | None = None,
                       long_step: float = REGULAR_STEP, responses: np.ndarray | None = None
                       ) -> Transport:
    """(shift, lag) of ``effort`` (n,) N m, as received with each sample, against the command
    ``u`` (n,) N m given at the same samples (the driven joint), by least squares over the grid:
    the shortest shift whose best lag fits about as well as the best of all (a lower bound of the
    delay under noise; exact without).  NaN efforts are ignored.  ``t_s`` (n,), the sample
    stamps: only samples whose last ``2 + max_delay`` steps are all within ``long_step`` x the
    median step are compared, if at least 50 are (a shift in samples is a shift in time only
    there; decision 0044).  ``responses`` (len(lags_s), n): ``lag_response`` of ``u`` for each
    lag, if already computed (the startup keeps them as it logs).  Raises ValueError when fewer
    than 50 samples remain."""
    u = np.asarray(u, dtype=float).reshape(-1)
    e = np.asarray(effort, dtype=float).reshape(-1)
    if u.shape != e.shape:
        raise ValueError(f"estimate_transport: command {u.shape} and effort {e.shape} differ")
    max_shift = NOMINAL_SHIFT + int(max_delay)
    k = np.arange(max_shift, len(u))
    k = k[np.isfinite(e[k])]
    if k.size < 50:
        raise ValueError(f"estimate_transport: {k.size} usable samples (need 50)")
    if t_s is not None:
        t = np.asarray(t_s, dtype=float).reshape(-1)
        if t.shape != u.shape:
            raise ValueError(f"estimate_transport: stamps {t.shape} and command {u.shape} differ")
        steps = np.diff(t)
        long = np.concatenate([[0], np.cumsum(steps > long_step * float(np.median(steps)))])
        regular = k[long[k] == long[k - max_shift]]    # no long step among the last max_shift
        if regular.size >= 50:
            k = regular
    if responses is not None and np.shape(responses) != (len(lags_s), u.size):
        raise ValueError(f"estimate_transport: responses {np.shape(responses)}, expected "
                         f"({len(lags_s)}, {u.size}) (one per lag and sample)")
    rms = np.empty((max_shift + 1, len(lags_s)))
    ek = e[k][None, :]
    shifted = k[None, :] - np.arange(max_shift + 1)[:, None]    # (shifts, samples) command indices
    for j, lag in enumerate(lags_s):
        y = lag_response(u, float(lag), period_s) if responses is None else responses[j]
        # all shifts at once; each row is reduced as the 1-D mean was, bit for bit (decision 0060)
        rms[:, j] = np.sqrt(np.mean((ek - y[shifted]) ** 2, axis=1))
    best = float(rms[NOMINAL_SHIFT:].min())       # a shift below the nominal is not physical
    # At the excitation's frequencies a lag of one period looks much like a delay of one sample,
    # and only the delay is predicted away: take the shortest shift that explains the record
    # about as well as the best (BIC margin, log n), i.e. the delay the record proves.
    for s in range(NOMINAL_SHIFT, max_shift + 1):
        j = int(np.argmin(rms[s]))
        r = float(rms[s, j])
        if r <= best * (1.0 + 1e-9) or (best > 0 and k.size * math.log((r / best) ** 2) < math.log(k.size)):
            break
    return Transport(max(0, s - NOMINAL_SHIFT), s, float(lags_s[j]), r, float(rms[NOMINAL_SHIFT].min()),
                     float(np.sqrt(np.mean(e[k] ** 2))))


def predictor_substeps(params: BaseParams, period_s: float, min_substeps: int = 5) -> int:
    """RK4 substeps per period of ``StatePredictor``: as fine as the simulator (the Coulomb term
    is steep where a velocity crosses zero), finer where the model needs it to be stable."""
    return max(int(min_substeps), stable_rk4_substeps(period_s, params))


class StatePredictor:
    """x(t_k) from x(t_k - m periods) and the m torques applied since (RK4 of the model)."""

    def __init__(self, params: BaseParams, period_s: float, min_substeps: int = 5) -> None:
        self.period_s = float(period_s)
        self.substeps = predictor_substeps(params, period_s, min_substeps)
        self._step = BufferedFunction(multi_step_function(self.substeps))
        self._step.input("p")[...] = params_vector(params)
        self._step.input("h")[...] = self.period_s / self.substeps

    def predict(self, x: np.ndarray, taus: Sequence[np.ndarray],
                steps_s: Sequence[float] | None = None) -> np.ndarray:
        """Roll ``x`` (4,) forward one period per torque (2,) N m of ``taus``, oldest first; with
        ``steps_s``, over those step lengths s instead (a long step in periods' worth of RK4)."""
        xs, tau_in, h_in = self._step.input("x"), self._step.input("tau"), self._step.input("h")
        xs[...] = x
        for i, tau in enumerate(taus):
            tau_in[...] = tau
            dt = self.period_s if steps_s is None else float(steps_s[i])
            n = max(1, math.ceil(dt / self.period_s - 1e-9))
            h_in[...] = dt / (n * self.substeps)
            for _ in range(n):
                self._step()
                xs[...] = self._step.output("x_next")
        out = xs.copy()
        if not np.isfinite(out).all():
            return np.asarray(x, dtype=float).copy()     # a diverged prediction: the measurement
        return out


class LagCompensator:
    """Commands for a motor whose torque follows them with a first-order lag ``lag_s``.

    The controller plans as if its torque ``w`` acted at once.  The command sent is the one that
    takes the lag's output from its present value y to ``w`` within ``horizon_s`` if held:
    ``u = (w - b y) / (1 - b)``, ``b = exp(-horizon_s / lag_s)``, clipped to ``bound_nm``.  That
    is a lead filter: per period it turns the lag's pole ``a = exp(-period_s / lag_s)`` into
    ``(a - b) / (1 - b)``, with a high-frequency gain ``1 / (1 - b)`` (a 10-ms horizon: 20 ms
    of lag act as 7.1 ms, gain 2.5; 5 ms as 4.1 ms, gain 1.16).  y is the lag driven by what
    was sent, so a clipped command is accounted for; ``sent`` returns the mean torque over each
    period, for the state predictor (decision 0033).
    """

    def __init__(self, lag_s: float, period_s: float, horizon_s: float, bound_nm: float) -> None:
        if not (lag_s > 0 and period_s > 0 and horizon_s > 0 and bound_nm > 0):
            raise ValueError(f"LagCompensator: lag {lag_s} s, period {period_s} s, horizon "
                             f"{horizon_s} s and bound {bound_nm} N m must all be > 0")
        self.lag_s, self.period_s, self.horizon_s = float(lag_s), float(period_s), float(horizon_s)
        self.bound_nm = float(bound_nm)
        self._a, self._c = lag_coefficients(lag_s, period_s)   # c: mean over a period (lag_response)
        self._b = math.exp(-horizon_s / lag_s)
        self.y = np.zeros(2)                                 # the lag's output now, N m

    def reset(self) -> None:
        self.y[...] = 0.0

    def command(self, w: np.ndarray) -> np.ndarray:
        """The command (2,) N m for the planned torque ``w`` (2,); a zero stays zero (a joint
        without a motor, a stop)."""
        w = np.asarray(w, dtype=float).reshape(2)
        u = np.clip((w - self._b * self.y) / (1.0 - self._b), -self.bound_nm, self.bound_nm)
        u[w == 0.0] = 0.0
        return u

    def sent(self, u: np.ndarray) -> np.ndarray:
        """Advance the lag over the period the command ``u`` (2,) acts; its mean torque there."""
        u = np.asarray(u, dtype=float).reshape(2)
        mean = u + (self.y - u) * self._c
        self.y = u + (self.y - u) * self._a
        return mean


__all__ = ["LAG_GRID_S", "NOMINAL_SHIFT", "LagCompensator", "LagResponses", "StatePredictor", "Transport",
           "estimate_transport", "lag_response", "predictor_substeps"]
