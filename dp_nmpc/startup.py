"""Identify the cell before the first swing-up: excite, fit, re-scale, then swing up (no rclpy).

``StartupController`` wraps the product controller by composition, as a user commissioning an
unknown cell would:

1. ``IDENTIFY`` (excitation): an open-loop two-sine torque at the prior model's two hanging
   modes on the driven joint, ramped in and out; its amplitude follows the driven joint's swing
   slowly (towards ``target_rad``), so a stiff cell gets more torque and a loose one less.  No
   per-sample feedback: a command that reacts to the motion correlates with the torque noise
   that caused it and biases the fit (measured: a PD excitation gave 15-20 % low parameters
   under 5 mN m of torque noise).  The passive torque is exactly 0.
2. The record (measured positions, commands) is fitted by inverse-dynamics least squares
   (``dp_sysid.quick_fit``) with a prior around the current model (its SD on viscous friction
   has an absolute floor, decision 0037); the fit is adopted if it
   explains the record clearly better than the prior (``min_improvement``: noise leaves the
   prior's residual almost as it is on a cell equal to it) and stays physical.  In lock-step
   simulation the result is taken into use after the *modelled* compute time ``fit_compute_s``
   (measured CPU recorded beside it; docs/decisions/0022-startup-identification.md); meanwhile
   the driven joint brakes.
   ``executor: process`` (real time) runs the fit in a spawned child process and the rebuild in
   a worker thread, so the loop keeps its period and its GIL (a fit in a thread of the loop's
   process held the GIL for about 1 s of CPU: 8 % of the samples stale on an idle machine,
   decision 0025); ``thread`` runs both in a worker thread.  The result is taken when done.
3. The inner controller is rebuilt by the factory (``make``) with the identified model and the
   shipped reference re-timed and re-scaled by the similarity transform to it
   (``dp_reference.rescale.scaled_reference``); it brakes to rest and swings up as always.
   ``adopted_params`` of that update hands the model to the estimator.
4. The excitation's command -> effort record also gives the measurement delay (whole samples,
   told apart from a torque lag: ``dp_nmpc.delay.estimate_transport``).  From
   ``min_delay_samples`` (3) on, each later state is rolled forward over it with the model and
   the torques of those periods before the inner controller sees it (``compensate_delay``;
   decision 0026).
5. The same record gives the motor's torque lag; each later command is led by it
   (``dp_nmpc.delay.LagCompensator``, ``lag_horizon_s``; decision 0033).

Why: with the model's own parameters the shipped swing-up succeeds on single base-parameter
errors of 10 % it otherwise fails on (measured in the decision record).  ``reset`` keeps the
identification (it is the cell's); ``forget`` starts over.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any, NamedTuple

import numpy as np

from dp_model import BaseParams
from dp_model.params import PRIOR_REL_SD, PRIOR_SD_FLOOR
from dp_model.robots import MAIN_TORQUE_LIMIT_NM, PLATFORM_TORQUE_LIMIT_NM, get_robot
from dp_model.settings import check_settings, from_mapping, setting

from .config import check_fields
from .delay import (
    LAG_GRID_S,
    LagCompensator,
    LagResponses,
    StatePredictor,
    Transport,
    estimate_transport,
)
from .interface import Controller, ControllerBase, Diagnostics, Mode, RunRecord, Status


@dataclass(frozen=True)
class StartupConfig:
    """Excitation and fit before the first swing-up (SI units: s, rad, N m)."""

    enabled: bool = setting(False, "identify the cell before the first swing-up (set where the "
                            "controller is built or in the robot file)")
    excitation_s: float = setting(2.0, "length of the excitation", unit="s", min=0.0, min_exclusive=True)
    ramp_s: float = setting(0.3, "target amplitude ramped in and out over this", unit="s", min=0.0)
    amplitude_nm: float = setting(0.015, "initial torque amplitude of each of the two sines",
                                  unit="N m", min=0.0, min_exclusive=True)
    target_rad: float = setting(0.6, "driven-joint swing the amplitude adapts towards", unit="rad",
                                min=0.0, min_exclusive=True)
    adapt_rate_1_s: float = setting(1.5, "amplitude adaptation: d ln(A)/dt = rate (1 - swing / target)",
                                    unit="1/s", min=0.0)
    swing_decay_s: float = setting(0.5, "time constant of the swing's peak follower", unit="s", min=0.0,
                                   min_exclusive=True)
    torque_limit_nm: float = setting(0.06, "excitation torque bound (sum of the two sines)", unit="N m",
                                     min=0.0, max=MAIN_TORQUE_LIMIT_NM)
    velocity_guard_rad_s: float = setting(25.0, "beyond this |dq| the excitation brakes and its "
                                          "amplitude halves, until |dq| is below half of it "
                                          "(decision 0029)", unit="rad/s", min=0.0)
    abort_rad_s: float = setting(35.0, "beyond this |dq| the excitation ends early", unit="rad/s",
                                 min=0.0)
    window: int = setting(21, "Savitzky-Golay window of the fit (odd, samples)", min=7)
    band_hz: float = setting(12.0, "the fit's equations low-passed to this (0 = off)", unit="Hz", min=0.0)
    aged_band_hz: float = setting(5.0, "the fit's band where its readings' timing noise exceeds "
                                  "aged_timing_sd_s: a reading age's noise is broadband, the "
                                  "excitation's modes are below 3 Hz (0 = never; decision 0051)",
                                  unit="Hz", min=0.0)
    aged_timing_sd_s: float = setting(2.5e-4, "timing noise of the readings (from their offsets "
                                      "off a smooth, dp_sysid.quick_fit.timing_noise_sd) beyond "
                                      "which the fit takes aged_band_hz: exact stamps gave at most "
                                      "0.12 ms, the real closed-loop run 0.92 ms "
                                      "(decision 0051)", unit="s", min=0.0)
    long_step: float = setting(2.5, "the fit leaves out the equations near a sample step longer "
                               "than this x the median (one missed sample is not; decision 0044)",
                               min=1.0, min_exclusive=True)
    transport_long_step: float = setting(1.5, "the delay is identified on the samples with no step "
                                         "longer than this x the median among their last "
                                         "2 + max_delay_samples (decision 0044)",
                                         min=1.0, min_exclusive=True)
    moving_rad_s: float = setting(0.3, "a joint's equation uses only samples faster than this",
                                  unit="rad/s", min=0.0)
    # defaults: the quick fit's prior (dp_model.params, the one source)
    prior_rel_sd_inertia: float = setting(PRIOR_REL_SD["P1"], "prior relative SD of P1..P6",
                                          min=0.0, min_exclusive=True)
    prior_rel_sd_friction: float = setting(PRIOR_REL_SD["b1"], "prior relative SD of b1, b2, cf1, "
                                           "cf2", min=0.0, min_exclusive=True)
    prior_sd_floor_viscous_nm_s: float = setting(PRIOR_SD_FLOOR["b1"], "least prior SD of b1 and b2: "
                                                 "a relative SD around a prior near zero would pin "
                                                 "it there (decision 0037)", unit="N m s/rad", min=0.0)
    max_change: float = setting(0.5, "a fit moving any P beyond this fraction is rejected", min=0.0)
    min_inertia_ratio: float = setting(0.2, "a fit whose mass matrix's smallest eigenvalue (over the "
                                       "elbow angle) is below this x the prior's is rejected: nearly "
                                       "singular (cells drawn +-20 % per P stay above 0.36; "
                                       "decision 0030)", min=0.0)
    torque_source: str = setting("effort", "torque of the fit: the measured effort (observe_torque), "
                                 "or the commands sent (decision 0024)", choices=("effort", "command"))
    min_improvement: float = setting(0.3, "adopt only if the fit's RMS torque residual is below this x "
                                     "the prior's: on a cell equal to the prior it stayed above 0.5 "
                                     "(torque noise, jitter, delay), on one 5 % off below 0.22 "
                                     "(decisions 0022, 0024, 0029)", min=0.0)
    compensate_latency: bool = setting(False, "the rebuilt NMPC compensates the identified loop delay "
                                       "(off: delay and torque lag are confounded; decision 0022)")
    max_compensation_s: float = setting(0.0125, "the most delay compensated (decision 0022)", unit="s",
                                        min=0.0)
    compensate_delay: bool = setting(True, "identify the measurement delay from the excitation's "
                                     "command -> effort record and predict the state over it "
                                     "(dp_nmpc/delay.py, decision 0026)")
    lag_horizon_s: float = setting(0.01, "the identified torque lag is compensated: each command takes "
                                   "the lag's output to the controller's torque within this time "
                                   "(a lead filter, dp_nmpc.delay.LagCompensator; 0: off; "
                                   "decision 0033)", unit="s", min=0.0)
    max_delay_samples: int = setting(10, "the longest measurement delay identified and predicted "
                                     "away, samples", min=0, max=40)
    delay_probe_s: float = setting(0.8, "excitation time at which the delay is identified from the "
                                   "record so far; one that will be re-stamped goes to the estimator "
                                   "at once, the excitation runs this much longer and the fit uses "
                                   "only what came after (0: at the end only; decision 0028)",
                                   unit="s", min=0.0)
    jitter_ratio: float = setting(1.5, "an excitation record whose longest sample step exceeds this "
                                  "x its median is jittered: an identified delay shorter than "
                                  "min_delay_samples is then re-stamped as measurement delay "
                                  "(decision 0028)", min=1.0)
    restamp_search: bool = setting(True, "fit the record re-stamped by several delays and keep the "
                                   "lowest residual (BIC margin over the rule's choice; the estimator "
                                   "follows): 0..delay for 1 to min_delay_samples - 1 samples on "
                                   "near-even stamps (decision 0032), and restamp_extra_samples "
                                   "(restamp_extra_jittered_samples on jittered stamps) beyond the "
                                   "identified delay (decision 0034)")
    restamp_extra_samples: int = setting(1, "restamp_search also fits this many samples beyond the "
                                         "identified delay on near-even stamps (a torque lag hides "
                                         "up to about one; decision 0034)", min=0, max=3)
    restamp_extra_jittered_samples: int = setting(2, "as restamp_extra_samples, on jittered stamps "
                                                  "(only there do re-stamps differ inside the record, "
                                                  "so the residual can tell them; decision 0034)",
                                                  min=0, max=3)
    min_delay_samples: int = setting(3, "the shortest identified delay predicted away, samples: "
                                     "1-2 the loop tolerates, and predicting them cost the "
                                     "organizer benchmark's cell 204 (decision 0026)", min=1)
    predict_stalls: bool = setting(True, "a state re-stamped by a shorter delay is rolled forward "
                                   "too where a stall made it older than min_delay_samples "
                                   "periods (decision 0055)")
    torque_headroom_sd: float = setting(
        4.0, "the driven joint's torque bound keeps this many SDs of the identified torque noise "
        "(the command -> effort residual) below the platform's limit: the platform raises on the "
        "measured effort (0: off; decision 0039)", min=0.0)
    min_torque_bound_nm: float = setting(0.10, "the least bound the headroom may leave (the "
                                         "references peak at 0.08 N m)", unit="N m", min=0.0,
                                         max=MAIN_TORQUE_LIMIT_NM)
    executor: str = setting("inline", "inline (lock-step simulation: adopted after fit_compute_s), "
                            "process (real time: fit in a child process, rebuild in a thread; the "
                            "loop brakes until both are done) or thread (both in a thread)",
                            choices=("inline", "process", "thread"))
    fit_compute_s: float = setting(0.25, "modelled compute time of fit and rebuild (lock-step "
                                   "simulation; docs/decisions/0022-startup-identification.md)",
                                   unit="s", min=0.0)

    def __post_init__(self) -> None:
        check_settings(self)
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type in ("int", "float") and not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"StartupConfig.{f.name} must be a finite number, got {v!r}")
        if self.window % 2 == 0:
            raise ValueError(f"StartupConfig.window must be odd, got {self.window}")
        if self.abort_rad_s < self.velocity_guard_rad_s:
            raise ValueError(f"StartupConfig.abort_rad_s ({self.abort_rad_s}) must be at least "
                             f"velocity_guard_rad_s ({self.velocity_guard_rad_s})")
        if 2 * self.ramp_s > self.excitation_s:
            raise ValueError(f"StartupConfig.ramp_s ({self.ramp_s}) must be at most half of "
                             f"excitation_s ({self.excitation_s})")

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> StartupConfig:
        check_fields(cls, values, "StartupConfig: unknown field(s)")
        return from_mapping(cls, values)


def load_startup_config(robot: str, path: str | None = None, **overrides: Any) -> StartupConfig:
    """The ``startup:`` section of ``dp_nmpc/config/{robot}.yaml`` (or ``path``), then overrides."""
    from .config import load_section

    return load_section(robot, "startup", StartupConfig.from_dict, path, **overrides)


def hanging_modes_hz(params: BaseParams) -> tuple[float, float]:
    """The two small-oscillation frequencies about hanging at rest, Hz (friction-free)."""
    m = params.mass_matrix(0.0)
    k = np.array([[params.P4 + params.P5, params.P5], [params.P5, params.P5]])
    w = np.sqrt(np.sort(np.real(np.linalg.eigvals(np.linalg.solve(m, k)))))
    return float(w[0] / (2 * math.pi)), float(w[1] / (2 * math.pi))


def fit_startup_record(t_s: np.ndarray, q: np.ndarray, u: np.ndarray, source: str, prior: BaseParams,
                       config: StartupConfig, period_s: float,
                       transport: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                       restamp: int | None = None
                       ) -> tuple[dict[str, Any], BaseParams, dict[str, float]]:
    """The fit of an excitation record and its verdict: (record, parameters to use, NMPC
    overrides).  ``transport``: (commands, efforts as received, stamps) of the driven joint per
    logged sample, for the measurement delay (``measurement_delay_samples`` in the record).  Pure
    (picklable arguments), so it can run in a child process."""
    from dp_sysid.quick_fit import fit_inverse_dynamics, narrows_band

    c = config
    cpu0 = time.thread_time()
    rec: dict[str, Any] = {"samples": len(t_s), "torque_source": source}
    params, overrides = prior, {}
    m = None
    if transport is not None and c.compensate_delay:
        try:
            tr = _estimate_transport(transport, period_s, c)
            rec.update(tr.as_record())
            m = tr.delay_samples
            bound = torque_bound(tr.rms_nm, c)
            if bound < MAIN_TORQUE_LIMIT_NM:
                overrides["main_torque_limit_nm"] = rec["torque_bound_nm"] = bound
        except ValueError as e:
            rec["measurement_delay_error"] = str(e)
    try:
        rel = {**{f"P{i}": c.prior_rel_sd_inertia for i in range(1, 7)},
               **{n: c.prior_rel_sd_friction for n in ("b1", "b2", "cf1", "cf2")}}
        floor = {"b1": c.prior_sd_floor_viscous_nm_s, "b2": c.prior_sd_floor_viscous_nm_s}

        search: range | tuple[()] = ()
        if restamp is None and m is not None:
            restamp = restamp_delay(t_s, m, c)
        if c.restamp_search and m is not None and restamp is not None:
            # Where the rule re-stamps none, 0..m: 1-2 samples on near-even stamps are measurement
            # delay or command latency, which the command -> effort record cannot tell apart and
            # the stamps' own jitter can (decision 0032).  The transport's delay is the least the
            # record proves, and a torque lag hides up to a sample of it: more are tried too
            # (decision 0034).
            # A probe's delay (mid-excitation, fewer samples) may exceed the whole record's: with
            # little torque noise an off-grid torque lag can make it a sample or two long, so the
            # search starts at the smaller of the two (decision 0063).
            extra = c.restamp_extra_jittered_samples if _jittered(t_s, c) else c.restamp_extra_samples
            top = min(max(m, restamp) + extra, c.max_delay_samples)
            search = range(min(restamp, m), top + 1)

        def fit_at(r: int | None, aged: bool = True, like: Any = None) -> Any:
            # re-stamped as the estimator was (or will be) told; else the fit searches a delay itself
            rt, rq, ru, delays = _restamped(t_s, q, u, source, r) if r else (t_s, q, u, {})
            if like is not None:        # the delay and lag that fit found: the search would again
                delays = {"delays": (like.delay_samples,),
                          "lags": (like.latency_samples - 1.5 - like.delay_samples,)}
            return fit_inverse_dynamics(rt, rq, ru, prior, prior_rel_sd=rel, prior_sd_floor=floor,
                                        window=c.window, moving_rad_s=c.moving_rad_s,
                                        band_hz=c.band_hz, long_step=c.long_step,
                                        aged_band_hz=c.aged_band_hz if aged else 0.0,
                                        aged_timing_sd_s=c.aged_timing_sd_s, measure_timing=True,
                                        **delays)

        if search:
            fits, errors = {}, {}
            for r in search:
                try:
                    # at band_hz: a re-stamp is a phase shift, seen best at the harmonics
                    fits[r] = fit_at(r, aged=False)
                except ValueError as e:          # that stamping gave an unphysical model
                    errors[r] = e
            rec["restamp_residuals_nm"] = {str(r): fits[r].residual_nm if r in fits else None
                                           for r in search}
            default = restamp                    # the rule's choice
            if not fits:
                raise errors[default]
            best = min(fits, key=lambda r: fits[r].residual_nm)
            if default in fits:
                # another re-stamp must beat the rule's by more than one parameter's BIC penalty
                n, r0 = sum(fits[default].samples), fits[default].residual_nm
                ratio = fits[best].residual_nm / r0 if r0 > 0 else 1.0
                best = best if ratio <= 0 or n * math.log(ratio**2) < -math.log(n) else default
            restamp = best
            fit = fits[restamp]
            if narrows_band(fit.timing_sd_s, c.aged_band_hz, c.aged_timing_sd_s):
                try:                    # the record's timing is noisy: at aged_band_hz
                    fit = fit_at(restamp, like=fit)
                except ValueError as e:          # unphysical there: the band_hz fit stands
                    rec["aged_band_error"] = str(e)
            if restamp > m:             # more than the transport proved: the stamps' verdict
                rec["transport_delay_samples"] = m
                rec["measurement_delay_samples"] = m = restamp
        else:
            fit = fit_at(restamp)
        if restamp is not None:
            rec["restamp_samples"] = int(restamp)
        v, v0 = fit.params.values(), prior.values()
        change = max(abs(v[f"P{i}"] / v0[f"P{i}"] - 1.0) for i in range(1, 7))
        inertia = fit.params.min_inertia() / prior.min_inertia()
        rec.update({"params": v, "latency_samples": fit.latency_samples, "residual_nm": fit.residual_nm,
                    "residual_prior_nm": fit.residual_prior_nm, "equations": list(fit.samples),
                    "max_inertia_gravity_change": change, "min_inertia_ratio": inertia,
                    "fit_band_hz": fit.band_hz,
                    "timing_sd_s": None if math.isnan(fit.timing_sd_s) else fit.timing_sd_s,
                    "delay_samples": fit.delay_samples})
        if change > c.max_change:
            rec["reason"] = f"rejected: a base parameter moved {change:.0%} (limit {c.max_change:.0%})"
        elif not inertia >= c.min_inertia_ratio:
            # the excitation stays near hanging, where only P1 + 2 P2 is seen: the fit can trade
            # P1 against P2 into a mass matrix no cell has (and an RK4 step of microseconds)
            rec["reason"] = (f"rejected: nearly singular mass matrix (smallest eigenvalue "
                             f"{inertia:.3g} x the prior's, limit {c.min_inertia_ratio:g})")
        elif not fit.residual_nm < c.min_improvement * fit.residual_prior_nm:
            rec["reason"] = (f"kept the prior: residual {fit.residual_nm:.3g} N m vs the prior's "
                             f"{fit.residual_prior_nm:.3g} N m (adopt below {c.min_improvement:g} x)")
        else:
            params = fit.params
            rec["adopt"] = True
        if c.compensate_latency:
            # The loop delay is identified even where the parameters are not (noise); at most
            # ``max_compensation_s`` of it is predicted away.
            steps = min(max(1, round(fit.latency_samples - 0.5)),
                        max(1, round(c.max_compensation_s / period_s)))
            overrides["latency_compensation_s"] = steps * period_s
            rec["latency_compensation_s"] = overrides["latency_compensation_s"]
    except ValueError as e:
        rec["reason"] = f"fit failed: {e}"
    rec.setdefault("adopt", False)
    rec["fit_cpu_s"] = time.thread_time() - cpu0
    return rec, params, overrides


def torque_bound(noise_sd_nm: float, config: StartupConfig) -> float:
    """The driven joint's torque bound, N m, for a torque noise of ``noise_sd_nm``: at most
    ``MAIN_TORQUE_LIMIT_NM``, ``torque_headroom_sd`` SDs below the platform's limit, at least
    ``min_torque_bound_nm``."""
    if config.torque_headroom_sd <= 0.0 or not math.isfinite(noise_sd_nm):
        return MAIN_TORQUE_LIMIT_NM
    room = PLATFORM_TORQUE_LIMIT_NM - config.torque_headroom_sd * max(noise_sd_nm, 0.0)
    return float(min(MAIN_TORQUE_LIMIT_NM, max(config.min_torque_bound_nm, room)))


def restamp_delay(t_s: Any, delay: int, config: StartupConfig) -> int:
    """The part of an identified delay taken as measurement delay and re-stamped: all of it when
    it is predicted (>= ``min_delay_samples``) or the stamps ``t_s`` jitter (longest step >
    ``jitter_ratio`` x the median), else none.  1-2 samples on near-even stamps may as well be
    command delay, on time at the sensor (cell 202 of the organizer benchmark); there the fit
    decides by its residual (``restamp_search``, decision 0032)."""
    if delay <= 0:
        return 0
    return int(delay) if delay >= config.min_delay_samples or _jittered(t_s, config) else 0


def _jittered(t_s: Any, config: StartupConfig) -> bool:
    """Whether the stamps ``t_s`` jitter: longest step > ``jitter_ratio`` x the median."""
    steps = np.diff(np.asarray(t_s, dtype=float))
    return steps.size > 0 and float(steps.max()) > config.jitter_ratio * float(np.median(steps))


def _restamped(t_s: np.ndarray, q: np.ndarray, u: np.ndarray, source: str, delay: int
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
    """The record for a measurement delay of ``delay`` samples, and the fit's delay search
    narrowed to it: sample k's values are those of sample k - delay, and under sample-time
    jitter only their own stamps time them right (decision 0028).  Efforts came with the same
    late samples as the positions, so both move back to the earlier stamps; commands are on
    time, so only the positions do (the fit does that for ``delays=(delay,)``); ``delay`` > 0."""
    if source == "effort":
        n = len(t_s) - delay
        return t_s[:n], q[delay:], u[delay:], {"delays": (0,)}
    return t_s, q, u, {"delays": (int(delay),)}


def _estimate_transport(transport: tuple[np.ndarray, np.ndarray, np.ndarray], period_s: float,
                        config: StartupConfig, responses: np.ndarray | None = None) -> Transport:
    """``estimate_transport`` of (commands, efforts, stamps), as the probe and the fit both use it
    (``responses``: the commands' lag responses, if kept as they were logged)."""
    u, e, t_s = transport
    return estimate_transport(u, e, period_s, config.max_delay_samples, t_s=t_s,
                              long_step=config.transport_long_step, responses=responses)


def _warm_up_fit() -> None:
    """One small fit in the worker process before the run: its first one imports SciPy's
    spline, Savitzky-Golay and Butterworth modules, 0.8-0.9 s of CPU that delayed the first
    swing-up beside a loaded loop (decision 0045)."""
    from dp_model import load_shipped
    from dp_sysid.quick_fit import fit_inverse_dynamics

    t = 0.0025 * np.arange(240)
    q = np.column_stack([0.4 * np.sin(2 * math.pi * 1.7 * t), 0.6 * np.sin(2 * math.pi * 2.9 * t)])
    u = np.column_stack([0.02 * np.sin(2 * math.pi * 1.7 * t), np.zeros_like(t)])
    with contextlib.suppress(ValueError):  # made-up motion: the fitted model may be unphysical
        fit_inverse_dynamics(t, q, u, load_shipped())


class _Logs(NamedTuple):
    """The excitation's per-sample logs (lists the loop appends to) and the probe's index."""

    t: list[float]
    q: list[np.ndarray]
    u: list[np.ndarray]
    e: list[np.ndarray]
    eraw: list[float]
    probe_index: int


#: make(params, nmpc_overrides) -> the product controller for that model.
MakeController = Callable[[BaseParams, dict[str, float]], Controller]


class StartupController(ControllerBase):
    """Excite, identify, rebuild, then delegate (see the module docstring)."""

    def __init__(self, make: MakeController, params: BaseParams, robot: str, config: StartupConfig,
                 brake: Callable[[np.ndarray], np.ndarray], period_s: float) -> None:
        self._make = make
        self.prior = params
        self.robot = get_robot(robot)
        self.config = config
        self._brake = brake
        self._period = period_s
        self._f = hanging_modes_hz(params)
        from dp_sysid import quick_fit  # noqa: F401 - imported now, not in the loop (SciPy: ~0.5 s)

        if config.compensate_delay:
            from dp_model.dynamics import multi_step_function

            from .delay import predictor_substeps

            multi_step_function(predictor_substeps(params, period_s))   # built now, not at hand-over
        self._procs: Any = None          # executor "process": the fit's worker, spawned now
        if config.executor == "process":
            from .commissioning import identification_pool

            self._procs = identification_pool()
            # Waited for: the controller is built before the cell is booked (decision 0013), and
            # a warm-up still running in the excitation took CPU from the loop beside burners.
            self._procs.submit(_warm_up_fit).result()

        self.inner: Controller | None = None
        self.identification: dict[str, Any] | None = None
        self._pool: Any = None           # the worker thread, kept for the run (closed by close())
        self._future: Any = None
        self.forget()
        if config.executor in ("thread", "process"):
            # Its thread started now, before the booking: started at the excitation's end, it
            # made late answers there beside burners (decision 0060).
            self._worker_pool().submit(int).result()

    # ------------------------------------------------------------------ state

    @property
    def hold_start(self) -> int:
        return self.inner.hold_start if self.inner is not None else 0

    def forget(self) -> None:
        """Drop the identification: the next update starts a new excitation. Work under way is
        waited for and dropped; the worker thread is kept (``reset`` at the run's start comes
        here, and a thread started at the excitation's end made late answers, decision 0060)."""
        if self._future is not None:
            from concurrent.futures import wait

            wait([self._future])
        if self.inner is not None:
            self.inner.close()
        self.inner = None
        self.identification = None
        self._t0: float | None = None
        self._working = False
        self._ready_at: float | None = None
        self._result: tuple[dict[str, Any], BaseParams, Controller] | None = None
        self._future = None
        self._log_t: list[float] = []
        self._log_q: list[np.ndarray] = []
        self._log_u: list[np.ndarray] = []
        self._responses = LagResponses(LAG_GRID_S, self._period)   # the probe's, kept as logged
        self._log_e: list[np.ndarray] = []       # per logged sample: its command's effort (NaN: not yet)
        self._log_eraw: list[float] = []         # per logged sample: the driven joint's effort received
        self._predictor: Any = None              # StatePredictor once a measurement delay is known
        self._lag: Any = None                    # LagCompensator once a torque lag is known
        self._delay = 0
        self._stalls_only = False                # the predictor rolls only states a stall made old
        self._sent: deque[np.ndarray] = deque(maxlen=self.config.max_delay_samples + 2)
        self._sent_t: deque[float] = deque(maxlen=self.config.max_delay_samples + 2)  # their stamps
        self._effort: np.ndarray | None = None   # the newest observe_torque value
        self._q_meas: tuple[float, np.ndarray] | None = None   # the newest observe_position value
        self._amp = self.config.amplitude_nm
        self._swing = 0.0
        self._guarding = False                   # braking after a velocity-guard crossing
        self._guard_brakes = 0                   # crossings so far
        self._tau_last: float | None = None
        self._excite_s = self.config.excitation_s   # longer once a delay was handed on early
        self._probed = False
        self._probe_delay: int | None = None       # delay handed to the estimator mid-excitation
        self._probe_index = 0                      # first logged sample filtered with it

    def reset(self) -> None:
        """Back to the state before the first update; an identification is kept (it is the cell's)."""
        self._sent.clear()
        self._sent_t.clear()
        if self._lag is not None:
            self._lag.reset()
        if self.inner is not None:
            self.inner.reset()
        else:
            self.forget()

    # ------------------------------------------------------------------ phases

    def _excite(self, tau: float, x: np.ndarray) -> np.ndarray:
        """The excitation command at excitation time ``tau`` (updates the amplitude)."""
        c = self.config
        a = self.robot.active
        dt = 0.0 if self._tau_last is None else max(tau - self._tau_last, 0.0)
        self._tau_last = tau
        self._swing = max(abs(float(x[a])), self._swing * math.exp(-dt / c.swing_decay_s))
        if tau > c.ramp_s:             # the ramp-in is not a sign of a stiff cell
            self._amp *= math.exp(c.adapt_rate_1_s * dt * (1.0 - self._swing / c.target_rad))
        self._amp = min(self._amp, c.torque_limit_nm / 2.0)
        ramp = 1.0 if c.ramp_s <= 0 else min(1.0, tau / c.ramp_s, max(0.0, (self._excite_s - tau) / c.ramp_s))
        w1, w2 = 2 * math.pi * self._f[0], 2 * math.pi * self._f[1]
        u = np.zeros(2)
        u[a] = self._amp * ramp * (math.sin(w1 * tau) + math.sin(w2 * tau + 1.0))
        return u

    def _guarded(self, tau: float, x: np.ndarray, vmax: float) -> np.ndarray:
        """The excitation, or the brake while a velocity-guard crossing lasts: a stuck joint lets
        the amplitude grow, and breaking free overshoots the target; ending the excitation there
        left the acrobot 0.7 s of record (decision 0029).  The braked samples are fitted too."""
        c = self.config
        if not self._guarding and vmax > c.velocity_guard_rad_s:
            self._guarding = True
            self._guard_brakes += 1
            self._amp *= 0.5
        elif self._guarding and vmax < 0.5 * c.velocity_guard_rad_s:
            self._guarding = False
        u = self._excite(tau, x)            # the amplitude keeps adapting to the swing
        return self._brake(x) if self._guarding else u

    def _work(self, t: float, t_s: np.ndarray, q: np.ndarray, u: np.ndarray, source: str = "command",
              transport: tuple[np.ndarray, np.ndarray] | None = None
              ) -> tuple[dict[str, Any], BaseParams, Controller]:
        """Fit the record (here, or in the worker process) and build the controller for the
        result (thread-safe: touches no state of the loop)."""
        c = self.config
        wall0, cpu0 = time.perf_counter(), time.thread_time()
        args = (t_s, q, u, source, self.prior, c, self._period, transport, self._probe_delay)
        if self._procs is not None:
            fit, params, overrides = self._procs.submit(fit_startup_record, *args).result()
        else:
            fit, params, overrides = fit_startup_record(*args)
        rec: dict[str, Any] = {"kind": "startup", "t": float(t), "excitation_hz": list(self._f),
                               "amplitude_nm": self._amp, "guard_brakes": self._guard_brakes, **fit}
        inner = self._make(params, overrides)
        here_cpu = time.thread_time() - cpu0
        rec.update({"cpu_s": here_cpu + (rec["fit_cpu_s"] if self._procs is not None else 0.0),
                    "wall_s": time.perf_counter() - wall0, "compute_s": c.fit_compute_s,
                    "executor": c.executor})
        return rec, params, inner

    def _probe(self, d: Diagnostics) -> None:
        """Identify the delay on the record so far; one that will be re-stamped is handed to the
        estimator now (``d``), so that the record the fit uses is filtered at the right stamps."""
        c = self.config
        self._probed = True
        if not c.compensate_delay:
            return
        try:
            tr = _estimate_transport(self._transport(), self._period, c, self._responses.array())
        except ValueError:
            return
        if restamp_delay(self._log_t, tr.delay_samples, c) > 0:
            self._probe_delay = d.measurement_delay_samples = tr.delay_samples
            self._probe_index = len(self._log_t)
            self._excite_s = c.excitation_s + c.delay_probe_s

    def _logs(self) -> _Logs:
        return _Logs(self._log_t, self._log_q, self._log_u, self._log_e, self._log_eraw,
                     self._probe_index)

    def _transport(self, logs: _Logs | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(commands, efforts as received, stamps) of the driven joint per logged sample (of
        ``logs``, default the current ones)."""
        lg = logs or self._logs()
        u = np.array(lg.u).reshape(-1, 2)[:, self.robot.active]
        return u, np.array(lg.eraw, dtype=float), np.array(lg.t, dtype=float)

    def _record(self, logs: _Logs | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
        """(t, q, torque, source) of the excitation: the measured efforts, without the last one
        or two samples whose effort is still to come, if every other sample got one; else the
        commands (an effort filed under the wrong sample would shift the fit's torque)."""
        lg = logs or self._logs()
        # Before the probe the estimator filtered at the wrong stamps; if the velocity abort cut
        # the excitation short after it, the whole record is still worth more than its rest.
        i = lg.probe_index if len(lg.t) >= 2 * lg.probe_index else 0
        t, q, u = np.array(lg.t[i:]), np.array(lg.q[i:]), np.array(lg.u[i:])
        e = np.array(lg.e[i:]).reshape(-1, 2)
        n = len(e)
        while n > max(len(e) - 2, 0) and not np.isfinite(e[n - 1]).all():
            n -= 1
        if self.config.torque_source == "effort" and n > 0 and np.isfinite(e[:n]).all():
            return t[:n], q[:n], e[:n], "effort"
        return t, q, u, "command"

    def _start_work(self, t: float) -> None:
        logs = self._logs()            # the loop logs into new lists from here on
        self._log_t, self._log_q, self._log_u, self._log_e, self._log_eraw = [], [], [], [], []
        if self.config.executor in ("thread", "process"):
            # The record's arrays are made in the worker: 0.7 ms of the loop's CPU (decision 0060).
            self._future = self._worker_pool().submit(self._work_on, t, logs)
        else:
            self._result = self._work_on(t, logs)
            self._ready_at = t + self.config.fit_compute_s

    def _work_on(self, t: float, logs: _Logs) -> tuple[dict[str, Any], BaseParams, Controller]:
        t_s, q, u, source = self._record(logs)
        return self._work(t, t_s, q, u, source, self._transport(logs))

    def _worker_pool(self) -> Any:
        """The thread that fits (or waits on the fit's process) and rebuilds; kept for the run."""
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor

            from .commissioning import normal_priority

            # the loop thread may run under SCHED_FIFO: its worker must not inherit that
            self._pool = ThreadPoolExecutor(1, thread_name_prefix="startup-fit",
                                            initializer=normal_priority)
        return self._pool

    def _take(self, t: float) -> tuple[dict[str, Any], BaseParams, Controller] | None:
        """The finished work: inline after its modelled compute time, a thread once it is done."""
        if self._future is not None:
            if not self._future.done():
                return None
            try:
                return self._future.result()
            except Exception as e:  # noqa: BLE001 - a failed fit falls back to the prior, the loop lives
                rec = {"kind": "startup", "t": float(t), "adopt": False, "reason": f"fit failed: {e!r}"}
                return rec, self.prior, self._make(self.prior, {})
            finally:
                self._future = None
        if self._ready_at is not None and t >= self._ready_at - 1e-12:
            return self._result
        return None

    # ------------------------------------------------------------------ the loop

    @property
    def recording(self) -> bool:
        """True while the excitation is being recorded: only then do ``observe_torque`` and
        ``observe_position`` keep what they are given (a caller may skip them otherwise)."""
        return self.inner is None and not self._working

    def observe_torque(self, t: float, tau_nm: np.ndarray) -> None:
        """The torque applied over the step that ended at the sample of ``t`` (its measured
        effort), given before that sample's ``feedback``: the fit's torque (decision 0024)."""
        if self.recording:
            self._effort = np.array(tau_nm, dtype=float).reshape(2)

    def observe_position(self, t: float, q_rad: np.ndarray) -> None:
        """The sample's measured positions (2,) rad, given before its ``feedback``: the fit's
        positions.  The estimator's are filtered through its model, and under a delay it has
        not been told and jitter they were off by enough to leave fits 15 % off (decision 0029)."""
        if self.recording:
            self._q_meas = (float(t), np.array(q_rad, dtype=float).reshape(2))

    def feedback(self, t: float, x: np.ndarray) -> tuple[np.ndarray, Diagnostics]:
        u, d = self._feedback(t, x)
        applied = None
        if self._lag is not None:
            u = self._lag.command(u)
            applied = self._lag.sent(u)       # the predictor rolls the torque the motor gives
        if self.inner is None or self._predictor is not None:    # no history kept without a use
            self._sent.append(np.array(u, dtype=float).reshape(2) if applied is None else applied)
            self._sent_t.append(float(t))
        return u, d

    def _now(self, t: float, x: np.ndarray) -> np.ndarray:
        """The state of now (the sample stamped ``t``): ``x``, the state at the stamp of the
        sample m = the identified delay before, rolled over those m steps (their stamps) with
        the torques acting then (the commands answering samples k-m-1 .. k-2)."""
        m = self._delay
        if self._predictor is None or x.shape != (4,) or not np.isfinite(x).all():
            return x
        known = len(self._sent_t) >= m
        if self._stalls_only and (not known or float(t) - self._sent_t[-m]
                                  <= (self.config.min_delay_samples - 0.5) * self._period):
            return x                 # no stall: as old as the loop tolerates (decision 0026)
        steps = np.diff(list(self._sent_t)[-m:] + [float(t)]) if known else np.full(m, self._period)
        sent = list(self._sent)[-(m + 1):-1] if len(self._sent) > 1 else []
        taus = [np.zeros(2)] * (m - len(sent)) + sent
        return self._predictor.predict(x, taus, steps)

    def _feedback(self, t: float, x: np.ndarray) -> tuple[np.ndarray, Diagnostics]:
        x = np.asarray(x, dtype=float).reshape(-1)
        if self.inner is not None:
            return self.inner.feedback(t, self._now(t, x))
        if x.shape != (4,) or not np.isfinite(x).all():
            return np.zeros(2), Diagnostics(Status.NAN_STATE, Mode.IDENTIFY, qp_iterations=0)
        if self._t0 is None:
            self._t0 = t
        tau = t - self._t0
        if not self._working:
            vmax = float(np.max(np.abs(x[2:])))
            e_now, self._effort = self._effort, None
            if e_now is not None and len(self._log_t) >= 2:
                # The torque over the step just ended is that of the command answering the
                # sample two back (it acts from the next period on), the fit's convention.
                self._log_e[len(self._log_t) - 2] = e_now
            if tau < self._excite_s and vmax <= self.config.abort_rad_s:
                u = self._guarded(tau, x, vmax)
                self._log_t.append(float(t))
                qm, self._q_meas = self._q_meas, None
                self._log_q.append(qm[1] if qm is not None and qm[0] == float(t) else x[:2].copy())
                self._log_u.append(u)
                if not self._probed and self.config.delay_probe_s > 0:
                    self._responses.append(float(u[self.robot.active]))
                self._log_e.append(np.full(2, np.nan))
                self._log_eraw.append(math.nan if e_now is None else float(e_now[self.robot.active]))
                d = Diagnostics(Status.OK, Mode.IDENTIFY, qp_iterations=0)
                if not self._probed and 0.0 < self.config.delay_probe_s <= tau:
                    self._probe(d)
                return u, d
            self._working = True
            self._start_work(t)
        done = self._take(t)
        if done is None:
            return self._brake(x), Diagnostics(Status.OK, Mode.IDENTIFY, qp_iterations=0)
        rec, params, inner = done
        self.identification = rec
        self.inner = inner
        m = int(rec.get("measurement_delay_samples", 0) or 0)
        restamp = int(rec.get("restamp_samples", 0) or 0)       # the estimate's own delay
        if self.config.compensate_delay and m >= max(1, self.config.min_delay_samples):
            self._predictor, self._delay = StatePredictor(params, self._period), m
            rec["measurement_delay_compensated_s"] = m * self._period
        elif self.config.compensate_delay and self.config.predict_stalls and restamp >= 1:
            self._predictor, self._delay = StatePredictor(params, self._period), restamp
            self._stalls_only = True
            rec["stalls_predicted_samples"] = restamp
        lag = float(rec.get("torque_lag_s", 0.0) or 0.0)
        if self.config.lag_horizon_s > 0 and lag > 0:
            bound = float(rec.get("torque_bound_nm", MAIN_TORQUE_LIMIT_NM))
            self._lag = LagCompensator(lag, self._period, self.config.lag_horizon_s, bound)
            for u_old in self._sent:           # the excitation's and the brake's torque still acting
                self._lag.sent(u_old)
            rec["torque_lag_compensated_s"] = lag
        u, d = self.inner.feedback(t, self._now(t, x))
        d.adopted_params = params.values()
        d.adaptation = rec
        if "restamp_samples" in rec:
            d.measurement_delay_samples = restamp
        return u, d

    def prepare(self) -> None:
        if self.inner is not None:          # only once it answered: it is built at hand-over
            self.inner.prepare()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        if self._procs is not None:
            self._procs.shutdown(wait=True, cancel_futures=True)
            self._procs = None
        if self.inner is not None:
            self.inner.close()

    def record(self) -> RunRecord:
        r = self.inner.record() if self.inner is not None else RunRecord()
        if self.identification is not None:
            r.adaptations = [self.identification, *r.adaptations]
        return r


__all__ = ["StartupConfig", "StartupController", "fit_startup_record", "hanging_modes_hz",
           "load_startup_config"]
