"""Continuous angles and filtered joint velocity from raw CloudPendulum samples (no ROS).

Methods, chosen by ``EstimatorConfig.method``:

``"kalman"`` (default)
    An extended Kalman filter on the ``dp_model`` dynamics. Prediction: RK4 of the base-parameter
    model over the *measured* step with the applied torque (``dp_model.multi_step_function``),
    plus white-acceleration process noise, ``sigma_acc_rad_s2`` at rest growing to
    ``sigma_acc_fast_factor`` times that above ``fuse_speed_rad_s[1]`` (the model's error grows
    with speed); correction: the unwrapped position and the hardware velocity, the latter
    modelled as lagging the true velocity by ``hw_lag_s`` (dq_hw = dq - hw_lag_s * ddq), a
    constant or (``estimate_lag``) a fifth filter state. Both are read at one random age per
    sample (``sigma_age_s``): correlated noise along the motion, -a * [dq, ddq] (decision 0064;
    without it the filter took the positions' timing noise for motion and was the worst of the
    filters on the real recordings). Its settings are chosen by leave-one-recording-out
    cross-validation on the open-loop recordings (``dp_estimator.tuning``).
``"fused"``
    The Kalman filter above and the kinematic one below side by side: per joint the Kalman
    velocity where the kinematic filter's |dq| is below ``fuse_speed_rad_s[0]``, the kinematic
    one above ``fuse_speed_rad_s[1]``, linear in between (the default until decision 0064; as it
    was: ``sigma_acc_fast_factor`` 1, ``sigma_age_s`` 0). Both estimate the hardware-velocity
    lag online as a state (``estimate_lag``, ``kin_sigma_lag0_s``); the option
    ``lag_source="regression"`` gives both the lag of one regression on the positions instead
    (``dp_estimator.lag_regression``, decision 0054).
``"kinematic"``
    ``dp_estimator.kinematic``: per joint [q, dq, ddq] with white jerk; position and lagged
    hardware velocity as measurements, both joints read at one random age per sample
    (``kin_sigma_age_s``, decision 0050); no model, no torque. Its settings are chosen by
    leave-one-recording-out cross-validation on the open-loop recordings
    (``dp_estimator.tuning``, ``python benchmarks/estimator_real.py``).
``"seed"``
    The spec's filter: wrapped position difference over the measured step fused with the
    hardware velocity (complementary weight ``w_pos``), a ``median_window``-sample median, then
    an EMA with ``ema_alpha``.

Measured figures (velocity error p95 against the zero-phase reference, per recording, with
the leave-one-out settings): README, "Velocity estimation"; the rationale:
docs/velocity_estimator.md.

Timing: with ``measurement_delay_samples`` = m > 0 (or ``set_measurement_delay``) the values of
sample k are filtered at the stamp of sample k - m with the torque given then: under sample-time
jitter the step before a late sample is not the step its values span (decision 0028).

Robustness (both methods): a step ``dt <= 0`` (repeated or out-of-order sample) returns the last
estimate unchanged; a gap longer than ``gap_s`` re-initialises the velocity from the hardware
value instead of differentiating across it; a sample with a non-finite or out-of-range position
or velocity is rejected (``rejected`` is set, the last good estimate is returned). Unwrapping
adds the wrapped difference of consecutive raw angles, so any number of turns is followed.
"""

from __future__ import annotations

import math
import warnings
from collections import deque
from dataclasses import dataclass, fields, replace
from functools import cache
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from dp_model import (
    NX,
    RK4_STABLE_Z_MAX,
    BaseParams,
    BufferedFunction,
    compile_cache,
    load_params,
    load_shipped,
    multi_step_function,
    stable_rk4_step_s,
    wrap_float,
    xdot_function,
)
from dp_model.settings import check_settings, setting, setting_of

from .kinematic import KinematicFilter, filter_step_function
from .lag_regression import LagRegression
from .noise import NoiseMonitor, noise_scale

METHODS = ("fused", "kinematic", "kalman", "seed")
#: Inputs of the compiled EKF steps (``ekf_lag_*`` has ``lag_rate`` in place of ``lag``).
_EKF_IN = ["x", "P", "tau", "h", "z", "qn", "rn", "lag", "p", "sa"]
_IGNORE_SD = 1.0e3   # measurement SD that removes a component from a correction
_MAX_DELAY = 16      # samples of measurement delay the estimator can re-stamp
#: EKF steps of up to this many substeps (a sample step up to 8 x 2.59 ms on cell 203) are
#: compiled, with the kinematic step; longer ones (gaps) run in CasADi's virtual machine.
COMPILED_SUBSTEPS = 8
#: Their compiler flags: without -march no FMA contraction, so the C code gives the virtual
#: machine's results bit for bit (checked on the real closed-loop run, tests/test_estimator.py).
CODEGEN_FLAGS = ("-O1", "-fPIC", "-shared")


@dataclass(frozen=True)
class EstimatorConfig:
    """Estimator settings (SI units); the chosen defaults and how: docs/velocity_estimator.md.

    Fields marked changeable at run time (``read_only=False``) take effect through ``set_config``
    on the next update; the others fix the filter's structure.
    """

    method: str = setting("kalman", "velocity estimator: kalman (EKF on dp_model), fused (Kalman at "
                          "low speed, kinematic at high speed), kinematic or seed (the spec's "
                          "filter)", choices=METHODS)
    # -- fused
    fuse_speed_rad_s: tuple[float, float] = setting(
        (2.0, 5.0), "fused: Kalman velocity below the first |dq|, kinematic above the second, "
        "linear between; kalman: the speeds of sigma_acc_fast_factor's schedule", unit="rad/s",
        min=0.0, length=2)
    # -- kinematic (dp_estimator.kinematic; chosen by dp_estimator.tuning)
    kin_sigma_jerk: float = setting(3000.0, "kinematic: white jerk", unit="rad/s^3 per sqrt(Hz)",
                                    min=0.0, min_exclusive=True)
    kin_sigma_q_rad: float = setting(0.005, "kinematic: position noise (quantisation, stale samples)",
                                     unit="rad", min=0.0, min_exclusive=True)
    kin_sigma_t_s: float = setting(0.0, "kinematic: sample-time error, adds kin_sigma_t_s * |dq| "
                                   "to the position noise", unit="s", min=0.0)
    kin_sigma_age_s: float = setting(0.001, "kinematic: SD of a reading's age, one per sample for both "
                                     "joints (positions and hardware velocities show the state that "
                                     "much earlier): correlated noise along the motion",
                                     unit="s", min=0.0)
    kin_sigma_dq_hw_rad_s: float = setting(1.0, "kinematic: hardware velocity noise", unit="rad/s",
                                           min=0.0, min_exclusive=True)
    kin_hw_lag_s: float = setting(0.0015, "kinematic: hardware velocity lag (initial value when "
                                  "estimated; the regression's prior)", unit="s", min=0.0)
    kin_sigma_lag0_s: float = setting(0.0005, "kinematic: > 0: the lag is a filter state, its "
                                      "initial SD", unit="s", min=0.0)
    kin_lag_rate: float = setting(0.00005, "kinematic: random walk of the lag", unit="s/sqrt(s)",
                                  min=0.0)
    lag_source: str = setting("filter", "filter: each filter estimates the lag as a state (the "
                              "kin_* and kalman lag settings); regression: one slow regression of "
                              "the hardware velocity on the positions' (dp_estimator.lag_regression, "
                              "prior kin_hw_lag_s) gives both filters their lag (decision 0054)",
                              choices=("filter", "regression"))
    # -- seed
    w_pos: float = setting(0.70, "seed: complementary weight of the position difference",
                           min=0.0, max=1.0, read_only=False)
    median_window: int = setting(3, "seed: median window", unit="samples", min=1)
    ema_alpha: float = setting(0.55, "seed: EMA weight of the newest value", min=0.0, max=1.0,
                               min_exclusive=True, read_only=False)
    # -- kalman
    params: str = setting("cell203", "kalman: model, a shipped parameter set name or a YAML path")
    sigma_acc_rad_s2: tuple[float, float] = setting(
        (5.0, 10.0), "kalman: model error as white acceleration (shoulder, elbow)",
        unit="rad/s^2", min=0.0, min_exclusive=True, length=2, read_only=False)
    sigma_acc_fast_factor: float = setting(
        4.0, "kalman: the white acceleration is sigma_acc_rad_s2 times this where the joint's |dq| "
        "is above fuse_speed_rad_s[1], linear in |dq| from 1 below fuse_speed_rad_s[0] (the "
        "model's error grows with speed; 1: constant)", min=0.0, min_exclusive=True,
        read_only=False)
    sigma_q_rad: float = setting(0.002, "kalman: position measurement noise SD", unit="rad",
                                 min=0.0, min_exclusive=True, read_only=False)
    sigma_t_s: float = setting(0.0, "kalman: sample-time error, adds sigma_t_s * |dq| to the "
                               "position SD", unit="s", min=0.0)
    sigma_age_s: float = setting(0.001, "kalman: SD of a reading's age, one per sample for both "
                                 "joints: correlated noise along the motion (step 0 of "
                                 "dp_estimator.tuning measures it, as kin_sigma_age_s)", unit="s",
                                 min=0.0, read_only=False)
    sigma_dq_hw_rad_s: float = setting(1.2, "kalman: hardware velocity measurement noise SD",
                                       unit="rad/s", min=0.0, min_exclusive=True, read_only=False)
    hw_lag_s: float = setting(0.003, "kalman: lag of the hardware velocity behind the true one "
                              "(the initial value when estimate_lag)", unit="s", min=0.0)
    estimate_lag: bool = setting(True, "kalman: hw_lag_s as a filter state (random walk), not a "
                                 "constant")
    sigma_lag_rate: float = setting(0.0003, "kalman: random walk of the lag", unit="s/sqrt(s)",
                                    min=0.0)
    sigma_lag0_s: float = setting(0.002, "kalman: initial SD of the lag", unit="s", min=0.0)
    max_lag_s: float = setting(0.01, "kalman: the lag estimate is kept in [0, max_lag_s]", unit="s",
                               min=0.0, min_exclusive=True)
    max_substep_s: float = setting(0.005, "kalman: RK4 substep bound of the prediction (lowered "
                                   "to what the model's friction stiffness allows)", unit="s",
                                   min=0.0, min_exclusive=True)
    reset_innovation_rad: float = setting(0.5, "kalman: a larger position innovation "
                                          "re-initialises the filter", unit="rad", min=0.0,
                                          min_exclusive=True, read_only=False)
    gate_sigma: float = setting(8.0, "kalman: position innovations beyond this many SDs are "
                                "not trusted", unit="SD", min=0.0, min_exclusive=True,
                                read_only=False)
    max_gated: int = setting(3, "kalman: more untrusted steps in a row re-initialise the filter",
                             unit="steps", min=0, read_only=False)
    # -- hardware-velocity noise, measured online (both filters)
    adapt_dq_hw_noise: bool = setting(True, "measure the hardware velocity's white noise online "
                                      "and widen its measurement SD where it exceeds "
                                      "dq_hw_noise_ref_rad_s")
    dq_hw_noise_ref_rad_s: tuple[float, float] = setting(
        (0.05, 0.34), "hardware-velocity noise the SDs above were chosen at (shoulder, elbow): "
        "a measured noise k times larger widens the SDs k times", unit="rad/s", min=0.0,
        min_exclusive=True, length=2)
    noise_window: int = setting(800, "samples of the online noise measurement (a running "
                                "median)", unit="samples", min=20)
    codegen: bool = setting(True, "the filter steps compiled with the system C compiler (the same "
                            "results, 3-5x faster in the control loop); false: CasADi's virtual "
                            "machine")
    # -- timing
    measurement_delay_samples: int = setting(
        0, "a sample's values are those of the sample this many before it: they are filtered at "
        "that sample's stamp (set by the controller's startup identification; decision 0028)",
        unit="samples", min=0, max=_MAX_DELAY, read_only=False)
    # -- robustness (both)
    gap_s: float = setting(0.05, "longer steps re-initialise the velocity from the hardware",
                           unit="s", min=0.0, min_exclusive=True)
    max_abs_position_rad: float = setting(1.0e4, "|q_raw| above this: sample rejected",
                                          unit="rad", min=0.0, min_exclusive=True, read_only=False)
    max_abs_velocity_rad_s: float = setting(100.0, "|dq_hw| above this: sample rejected",
                                            unit="rad/s", min=0.0, min_exclusive=True,
                                            read_only=False)

    def __post_init__(self) -> None:
        check_settings(self)
        if not self.fuse_speed_rad_s[0] < self.fuse_speed_rad_s[1]:
            raise ValueError("EstimatorConfig.fuse_speed_rad_s must be (low, high) with low < high")


@cache
def _rk4_step_jacobian() -> ca.Function:
    """One RK4 step and its Jacobian: (x, tau, h, p) -> (x+, d x+ / d x)."""
    x = ca.SX.sym("x", NX)
    tau = ca.SX.sym("tau", 2)
    h = ca.SX.sym("h")
    p = ca.SX.sym("p", 12)
    xn = multi_step_function(1)(x, tau, h, p)
    return ca.Function("rk4_step_jac", [x, tau, h, p], [xn, ca.jacobian(xn, x)])


@cache
def _ekf_correction() -> ca.Function:
    """Propagate P with the prediction's Jacobian F over dt and correct with z:
    (x_pred, F, P, tau, dt, z, qn, rn, lag, p, sa) -> (x+, P+, innovation, normalised innovation).

    ``sa``: SD (s) of a reading's age, one per sample for both joints: it moves the measurement
    by -a * [dq, ddq], added to R as that correlated noise (as the kinematic filter does)."""
    x_pred = ca.SX.sym("x_pred", NX)
    F = ca.SX.sym("F", NX, NX)
    P = ca.SX.sym("P", NX, NX)
    tau = ca.SX.sym("tau", 2)
    dt = ca.SX.sym("dt")
    z = ca.SX.sym("z", NX)
    qn = ca.SX.sym("qn", 2)
    rn = ca.SX.sym("rn", NX)
    lag = ca.SX.sym("lag")
    p = ca.SX.sym("p", 12)
    sa = ca.SX.sym("sa")
    Q = ca.SX.zeros(NX, NX)
    for j in range(2):           # continuous white acceleration on joint j, integrated over dt
        s2 = qn[j] ** 2
        Q[j, j] = s2 * dt**3 / 3
        Q[j, j + 2] = Q[j + 2, j] = s2 * dt**2 / 2
        Q[j + 2, j + 2] = s2 * dt
    P_pred = F @ P @ F.T + Q
    xs = ca.SX.sym("xs", NX)      # measurement model z = [q, dq - lag * ddq], linearised at x_pred
    zs = ca.vertcat(xs[0:2], xs[2:4] - lag * xdot_function()(xs, tau, p)[2:4])
    meas = ca.Function("meas", [xs, tau, lag, p], [zs, ca.jacobian(zs, xs)])
    z_pred, H = meas(x_pred, tau, lag, p)
    g = ca.vertcat(x_pred[2:4], xdot_function()(x_pred, tau, p)[2:4])   # d z / d t
    R = ca.diag(rn**2) + sa**2 * (g @ g.T)
    S = H @ P_pred @ H.T + R
    K = ca.solve(S, H @ P_pred).T
    innov = z - z_pred
    x_post = x_pred + K @ innov
    IKH = ca.SX.eye(NX) - K @ H
    P_post = IKH @ P_pred @ IKH.T + K @ R @ K.T
    P_post = 0.5 * (P_post + P_post.T)
    nis = innov / ca.sqrt(ca.diag(S))   # normalised innovation per component
    return ca.Function("ekf_correction", [x_pred, F, P, tau, dt, z, qn, rn, lag, p, sa],
                       [x_post, P_post, innov, nis])


@cache
def _ekf_function(substeps: int) -> ca.Function:
    """One EKF step: (x, P, tau, h, z, qn, rn, lag, p, sa) -> (x+, P+, innovation, normalised innovation).

    x (4,), P (4, 4), tau (2,) N m, h substep s (``substeps`` RK4 steps of h), z = [q, dq_hw],
    qn (2,) acceleration noise SD rad/s^2, rn (4,) measurement noise SD, lag s, p (12,), sa the
    reading age's SD s (``_ekf_correction``).

    The prediction's Jacobian is the product of the substeps' Jacobians (the chain rule, so the
    same F as differentiating the composed map), chained at run time: building it costs about
    the same for any ``substeps``.  Differentiating the expanded n-step expression instead took
    ~13 ms per substep, in the control loop the first time a long sample interval came (a 40-ms
    interval cost 0.2 s there, which made the next interval long too: the estimator stalls seen
    in the real-time dry runs of 2026-12-13).
    """
    x = ca.MX.sym("x", NX)
    P = ca.MX.sym("P", NX, NX)
    tau = ca.MX.sym("tau", 2)
    h = ca.MX.sym("h")
    z = ca.MX.sym("z", NX)
    qn = ca.MX.sym("qn", 2)
    rn = ca.MX.sym("rn", NX)
    lag = ca.MX.sym("lag")
    p = ca.MX.sym("p", 12)
    sa = ca.MX.sym("sa")
    xk, F = _chained_prediction(x, tau, h, p, substeps)
    out = _ekf_correction()(xk, F, P, tau, substeps * h, z, qn, rn, lag, p, sa)
    return ca.Function(f"ekf_{substeps}", [x, P, tau, h, z, qn, rn, lag, p, sa], out, _EKF_IN,
                       ["x_post", "P_post", "innov", "nis"])


def _chained_prediction(x: ca.MX, tau: ca.MX, h: ca.MX, p: ca.MX, substeps: int) -> tuple[ca.MX, ca.MX]:
    """``substeps`` RK4 steps of ``h`` from ``x`` and the product of their Jacobians."""
    step = _rk4_step_jacobian()
    xk, F = x, ca.MX.eye(NX)
    for _ in range(int(substeps)):
        xk, J = step(xk, tau, h, p)
        F = J @ F
    return xk, F


@cache
def _ekf_lag_function(substeps: int) -> ca.Function:
    """The EKF step with the hardware-velocity lag as a fifth state (random walk):
    (xa (5,), Pa (5, 5), tau, h, z, qn, rn, sl, p, sa) -> (xa+, Pa+, innovation, normalised innovation).

    Same prediction as ``_ekf_function`` on the first four states (the lag is constant plus
    white noise of SD ``sl`` s per sqrt(s)); measurement z = [q, dq - lag * ddq], linearised in
    all five states, so the lag is corrected wherever the acceleration makes it visible.
    """
    na = NX + 1
    xa = ca.MX.sym("xa", na)
    Pa = ca.MX.sym("Pa", na, na)
    tau = ca.MX.sym("tau", 2)
    h = ca.MX.sym("h")
    z = ca.MX.sym("z", NX)
    qn = ca.MX.sym("qn", 2)
    rn = ca.MX.sym("rn", NX)
    sl = ca.MX.sym("sl")
    p = ca.MX.sym("p", 12)
    sa = ca.MX.sym("sa")
    xk, F = _chained_prediction(xa[0:NX], tau, h, p, substeps)
    dt = substeps * h
    Fa = ca.diagcat(F, ca.MX(1))
    Q = ca.MX.zeros(na, na)
    for j in range(2):
        s2 = qn[j] ** 2
        Q[j, j] = s2 * dt**3 / 3
        Q[j, j + 2] = s2 * dt**2 / 2
        Q[j + 2, j] = s2 * dt**2 / 2
        Q[j + 2, j + 2] = s2 * dt
    Q[NX, NX] = sl**2 * dt
    x_pred = ca.vertcat(xk, xa[NX])
    P_pred = Fa @ Pa @ Fa.T + Q
    xs = ca.SX.sym("xs", na)
    ts = ca.SX.sym("ts", 2)
    ps = ca.SX.sym("ps", 12)
    acc = xdot_function()(xs[0:NX], ts, ps)[2:4]
    zs = ca.vertcat(xs[0:2], xs[2:4] - xs[NX] * acc)
    meas = ca.Function("meas_lag", [xs, ts, ps], [zs, ca.jacobian(zs, xs), ca.vertcat(xs[2:4], acc)])
    z_pred, H, g = meas(x_pred, tau, p)
    R = ca.diag(rn**2) + sa**2 * (g @ g.T)   # the reading's age (``_ekf_correction``)
    S = H @ P_pred @ H.T + R
    K = ca.solve(S, H @ P_pred).T
    innov = z - z_pred
    x_post = x_pred + K @ innov
    IKH = ca.MX.eye(na) - K @ H
    P_post = IKH @ P_pred @ IKH.T + K @ R @ K.T
    P_post = 0.5 * (P_post + P_post.T)
    nis = innov / ca.sqrt(ca.diag(S))
    return ca.Function(f"ekf_lag_{substeps}", [xa, Pa, tau, h, z, qn, rn, sl, p, sa],
                       [x_post, P_post, innov, nis], [*_EKF_IN[:7], "lag_rate", "p", "sa"],
                       ["x_post", "P_post", "innov", "nis"])


@cache
def compiled_steps(estimate_lag: bool) -> dict[str, ca.Function]:
    """Function name -> compiled function: the EKF steps of 1..``COMPILED_SUBSTEPS`` substeps
    (``estimate_lag``: the lag as a state) and the kinematic step, one library in the compile
    cache (``dp_model.compile_cache``, built once per machine); {} without a C compiler (warned)."""
    step = _ekf_lag_function if estimate_lag else _ekf_function
    fs = [step(n) for n in range(1, COMPILED_SUBSTEPS + 1)] + [filter_step_function()]
    try:
        out = compile_cache.compiled_functions(fs, CODEGEN_FLAGS, "estimator", {"with_header": False})
    except compile_cache.CompileError as e:
        warnings.warn(f"{e}: the velocity estimator runs in CasADi's virtual machine (slower); "
                      "install gcc for the compiled path", stacklevel=2)
        return {}
    return {f.name(): c for f, c in zip(fs, out, strict=True)}


def _load_model(spec: str | BaseParams) -> BaseParams:
    if isinstance(spec, BaseParams):
        return spec
    if spec.endswith((".yaml", ".yml")) or Path(spec).is_file():
        return load_params(spec)
    return load_shipped(spec)


@dataclass
class _Counters:
    samples: int = 0
    rejected: int = 0
    repeats: int = 0
    gaps: int = 0
    resets: int = 0
    gated: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class VelocityEstimator:
    """Continuous angles and filtered velocity from raw CloudPendulum samples.

    ``update(t [s], q_raw (2,) rad (wrapped or not), dq_hw (2,) rad/s, tau (2,) N m or None)
    -> (q (2,) rad continuous, dq (2,) rad/s)``; ``tau`` is the torque applied since the
    previous sample (None: the last one given, initially zero). After each call ``rejected``
    tells whether the sample was refused and ``status`` is one of ``init``, ``ok``, ``repeat``,
    ``gap``, ``reset``, ``rejected``.

    Parameters
    ----------
    config : EstimatorConfig, optional
        Method and tuning; default ``EstimatorConfig()`` (``fused``).
    params : BaseParams, optional
        Model of the Kalman prediction; default from ``config.params``.
    """

    def __init__(self, config: EstimatorConfig | None = None, params: BaseParams | None = None) -> None:
        self.config = config or EstimatorConfig()
        self.counters = _Counters()
        self.rejected = False
        self.status = "init"
        self._p = None
        self._max_substep_s = self.config.max_substep_s
        if self.config.method in ("kalman", "fused"):
            self._use_model(_load_model(params if params is not None else self.config.params))
        self._fns: dict[int, BufferedFunction] = {}
        self._views: dict[int, tuple[Any, ...]] = {}
        c = self.config
        # With the regression, neither filter has a lag state: both get its estimate each step.
        self._regress = c.lag_source == "regression"
        self._lag_state = c.estimate_lag and not self._regress
        self._compiled = compiled_steps(self._lag_state) if c.codegen and c.method != "seed" else {}
        self._build_steps()
        self._bank = KinematicFilter(c.kin_sigma_jerk, c.kin_sigma_q_rad, c.kin_sigma_t_s,
                                   c.kin_sigma_dq_hw_rad_s, c.kin_hw_lag_s, gate=c.gate_sigma,
                                   reset_rad=c.reset_innovation_rad,
                                   lag_rate=0.0 if self._regress else c.kin_lag_rate,
                                   sigma_lag0=0.0 if self._regress else c.kin_sigma_lag0_s,
                                   max_lag_s=c.max_lag_s,
                                   sigma_age=c.kin_sigma_age_s,
                                   step_function=self._compiled.get("kinematic_step"))
        self._rn = np.array([c.sigma_q_rad] * 2 + [c.sigma_dq_hw_rad_s] * 2)
        self._noise = NoiseMonitor(c.noise_window)
        self._gated = 0
        self._tau = np.zeros(2)
        self.reset()

    # ------------------------------------------------------------------ state

    def reset(self) -> None:
        """Forget the history; the next sample initialises the estimate."""
        self._t: float | None = None
        self._q_raw = np.zeros(2)
        self._q = np.zeros(2)           # continuous measured angle
        self._x = np.zeros(NX)          # estimate [q, dq]
        self._P = np.eye(NX)
        self._lag = self.config.hw_lag_s            # hardware-velocity lag estimate, s
        self._lag_reg = (LagRegression(min(self.config.kin_hw_lag_s, self.config.max_lag_s),
                                       self.config.max_lag_s) if self._regress else None)
        if self._lag_reg is not None:
            self._lag = self._lag_reg.lag_s
        self._lag_var = self.config.sigma_lag0_s**2  # its variance (kept across re-initialisations)
        self._hist: deque[np.ndarray] = deque(maxlen=self.config.median_window)
        self._ema = np.zeros(2)
        # (stamp s, torque given) of the last distinct samples: the values' own stamps
        self._stamps: deque[tuple[float, Any]] = deque(maxlen=_MAX_DELAY + 1)

    def set_config(self, config: EstimatorConfig) -> None:
        """Use ``config`` from the next update on; only its run-time fields may differ
        (ValueError naming the others). The estimate itself is kept."""
        fixed = [f.name for f in fields(config) if setting_of(f).read_only
                 and getattr(config, f.name) != getattr(self.config, f.name)]
        if fixed:
            raise ValueError(f"EstimatorConfig: {fixed} cannot change while the estimator runs")
        if config.measurement_delay_samples != self.config.measurement_delay_samples:
            self._restamp_last(config.measurement_delay_samples)
        self.config = c = config
        self._rn = np.array([c.sigma_q_rad] * 2 + list(c.sigma_dq_hw_rad_s * self.noise_scale))
        for f in self._fns.values():
            self._set_constants(f)

    def set_measurement_delay(self, samples: int) -> None:
        """From the next update on, a sample's values are those of the sample ``samples`` before
        it (0-16; ValueError otherwise). The estimate is kept; the last sample's values are
        re-stamped at once, so the change costs no step."""
        if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or not \
                0 <= int(samples) <= _MAX_DELAY:
            raise ValueError(f"VelocityEstimator: measurement_delay_samples must be a whole number "
                             f"in [0, {_MAX_DELAY}], got {samples!r}")
        self._restamp_last(int(samples))
        self.config = replace(self.config, measurement_delay_samples=int(samples))

    def _restamp_last(self, delay: int) -> None:
        """The last sample's values re-stamped for ``delay``, so a change costs no step."""
        if self._t is not None and self._stamps:
            self._t = self._stamps[max(0, len(self._stamps) - 1 - delay)][0]

    @property
    def measurement_delay_samples(self) -> int:
        return self.config.measurement_delay_samples

    def _restamp(self, t: float, tau: Any) -> tuple[float, Any]:
        """(stamp, torque) the values of the sample stamped ``t`` belong to."""
        if not math.isfinite(t):
            return t, tau
        last = self._stamps[-1][0] if self._stamps else -math.inf
        if t > last:
            self._stamps.append((t, tau))
        delay = self.config.measurement_delay_samples
        if delay == 0:
            return t, tau
        if t < last:                                      # out of order: a repeat of the last
            return (self._t if self._t is not None else t), None
        return self._stamps[max(0, len(self._stamps) - 1 - delay)]

    def set_params(self, params: BaseParams) -> None:
        """Predict with ``params`` from the next update on (a model identified online); the
        estimate itself is kept."""
        if self.config.method in ("kalman", "fused"):
            self._use_model(params)
            for f in self._fns.values():
                f.input("p")[...] = self._p
            # Its friction may need shorter substeps: those counts are built at first use
            # (1-5 ms each, chained), not all here at once inside the callback.

    def _use_model(self, params: BaseParams) -> None:
        # RK4 substeps no longer than the model's stiff friction allows near rest (an unstable
        # step multiplies the velocity error instead of damping it): 2.59 ms for cell 203 (one
        # step per 400-Hz update, two per 200-Hz CloudPendulum sample), 1.17 ms for the
        # benchmark's cell 204, at the model's eps 0.05 rad/s.  The filter's correction keeps it
        # well-behaved inside the limit, so no margin is added (each substep costs ~0.1 ms).
        self._p = params.to_vector()
        self._max_substep_s = min(self.config.max_substep_s,
                                  stable_rk4_step_s(params, z_max=RK4_STABLE_Z_MAX))

    @property
    def initialised(self) -> bool:
        return self._t is not None

    @property
    def lag_s(self) -> float:
        """Current hardware-velocity lag: the estimate (``estimate_lag``) or ``hw_lag_s``."""
        return self._lag

    @property
    def dq_hw_noise_rad_s(self) -> np.ndarray:
        """(2,) measured white-noise SD of the hardware velocity (NaN until measured), rad/s."""
        return self._noise.sigma.copy()

    @property
    def noise_scale(self) -> np.ndarray:
        """(2,) factor on the hardware velocity's measurement SDs now (1: as configured)."""
        if not self.config.adapt_dq_hw_noise:
            return np.ones(2)
        return noise_scale(self._noise.sigma, self.config.dq_hw_noise_ref_rad_s)

    @property
    def estimate(self) -> tuple[np.ndarray, np.ndarray]:
        """Last good (q (2,) rad, dq (2,) rad/s) (copies)."""
        if self.config.method == "fused" and self._t is not None:
            s0, s1 = self.config.fuse_speed_rad_s
            xk, vk = self._x, self._bank.x
            # ``fuse`` per joint on floats (the same arithmetic; array ops cost ~1 us each here)
            out = []
            for j in range(2):
                dk = float(vk[0, j, 1])
                w = min(max((abs(dk) - s0) / (s1 - s0), 0.0), 1.0)
                out.append((1.0 - w) * float(xk[2 + j]) + w * dk)
            return self._x[0:2].copy(), np.array(out)
        return self._x[0:2].copy(), self._x[2:4].copy()

    # ------------------------------------------------------------------ update

    def update(self, t: float, q_raw: Any, dq_hw: Any, tau: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """Process one raw sample; see the class docstring."""
        cfg = self.config
        self.counters.samples += 1
        t, tau = self._restamp(t, tau)
        if tau is not None:
            tau_a = np.array(tau, dtype=float).reshape(2)
            if math.isfinite(tau_a[0]) and math.isfinite(tau_a[1]):
                self._tau = tau_a
        qr = np.array(q_raw, dtype=float).reshape(2)
        dqh = np.array(dq_hw, dtype=float).reshape(2) if dq_hw is not None else np.full(2, np.nan)
        # Checks on floats: numpy reductions on 2-vectors cost microseconds each in the loop.
        q0, q1, v0, v1 = float(qr[0]), float(qr[1]), float(dqh[0]), float(dqh[1])
        mp, mv = cfg.max_abs_position_rad, cfg.max_abs_velocity_rad_s
        if not (math.isfinite(t) and math.isfinite(q0) and math.isfinite(q1) and math.isfinite(v0)
                and math.isfinite(v1) and abs(q0) <= mp and abs(q1) <= mp and abs(v0) <= mv
                and abs(v1) <= mv):
            return self._reject()
        if self._t is None:
            self._init(t, qr, qr.copy(), dqh)
            self.status = "init"
            return self.estimate
        dt = t - self._t
        if dt <= 0.0:
            self.counters.repeats += 1
            self.rejected = False
            self.status = "repeat"
            return self.estimate
        qp, qrp = self._q, self._q_raw
        q = np.array([float(qp[0]) + wrap_float(q0 - float(qrp[0])),
                      float(qp[1]) + wrap_float(q1 - float(qrp[1]))])
        if dt > cfg.gap_s:
            self.counters.gaps += 1
            if self._lag_reg is not None:     # a gap, not a filter's re-initialisation, restarts it
                self._lag_reg.reset()
            self._init(t, qr, q, dqh)
            self.status = "gap"
            return self.estimate
        if self._lag_reg is not None:
            self._lag = lag = self._lag_reg.update(dt, q, dqh)
            self._bank.x[0, 0, 3] = lag
            self._bank.x[0, 1, 3] = lag
        if self._noise.add(dt, q, dqh) and cfg.adapt_dq_hw_noise:
            k = self.noise_scale
            self._bank.sv_scale2 = k**2
            self._rn[2:4] = cfg.sigma_dq_hw_rad_s * k
        if cfg.method == "seed":
            self._seed_step(dt, q, dqh)
            self.status = "ok"
        elif cfg.method == "kinematic":
            self._bank.step(dt, q, dqh)
            self._x[0:2] = self._bank.x[0, :, 0]
            self._x[2:4] = self._bank.x[0, :, 1]
            self.counters.gated += int(self._bank.gated.sum())
            reset = bool(self._bank.resets.any())
            self.counters.resets += int(reset)
            self.status = "reset" if reset else "ok"
        else:
            reset = self._kalman_step(dt, q, dqh)
            if cfg.method == "fused":
                self._bank.step(dt, q, dqh)
                reset = reset or bool(self._bank.resets.any())
            self.status = "reset" if reset else "ok"
        self._t, self._q_raw, self._q = t, qr, q
        self.rejected = False
        return self.estimate

    def _reject(self) -> tuple[np.ndarray, np.ndarray]:
        self.counters.rejected += 1
        self.rejected = True
        self.status = "rejected"
        return self.estimate

    def _init(self, t: float, qr: np.ndarray, q: np.ndarray, dqh: np.ndarray) -> None:
        self._t, self._q_raw, self._q = t, qr, q
        self._noise.restart(q, dqh)
        self._x = np.concatenate([q, dqh])
        cfg = self.config
        self._P = np.diag([cfg.sigma_q_rad**2] * 2 + [cfg.sigma_dq_hw_rad_s**2] * 2)
        self._P_cross = None            # covariance of lag and state (estimate_lag)
        self._hist.clear()
        self._hist.append(dqh.copy())
        self._ema = dqh.copy()
        self._gated = 0
        if cfg.method in ("kinematic", "fused"):
            self._bank.init(q, dqh)
        self.rejected = False

    def _seed_step(self, dt: float, q: np.ndarray, dqh: np.ndarray) -> None:
        cfg = self.config
        fused = cfg.w_pos * (q - self._q) / dt + (1.0 - cfg.w_pos) * dqh
        self._hist.append(fused)
        med = np.median(np.asarray(self._hist), axis=0)
        self._ema = cfg.ema_alpha * med + (1.0 - cfg.ema_alpha) * self._ema
        self._x[0:2] = q
        self._x[2:4] = self._ema

    def _kalman_step(self, dt: float, q: np.ndarray, dqh: np.ndarray) -> bool:
        """One EKF step; True if the filter had to be re-initialised from the measurement.

        A position innovation beyond ``gate_sigma`` standard deviations (a stale position behind a
        late stamp, as after CloudPendulum network gaps) is not trusted: that step is corrected by
        the hardware velocity only. A huge one, or ``max_gated`` gated steps in a row, re-initialise.
        """
        cfg = self.config
        n = max(1, math.ceil(dt / self._max_substep_s - 1e-9))
        fn, x_in, P_in, tau_in, h_in, z, rn, x_out, P_out, innov, nis = self._ekf_views(n)
        if self._lag_state:          # the augmented state [q, dq, lag] and its covariance
            x_in[0:NX] = self._x
            x_in[NX] = self._lag
            P_in[:NX, :NX] = self._P
            P_in[NX, NX] = self._lag_var
            cross = 0.0 if self._P_cross is None else self._P_cross
            P_in[NX, :NX] = cross
            P_in[:NX, NX] = cross
        else:
            x_in[...] = self._x
            P_in[...] = self._P
            if self._regress:
                fn.input("lag")[0] = self._lag
        tau_in[...] = self._tau
        h_in[0] = dt / n
        z[0], z[1], z[2], z[3] = q[0], q[1], dqh[0], dqh[1]
        rn[...] = self._rn
        if cfg.sigma_acc_fast_factor != 1.0:     # the model's error as white acceleration, by speed
            s0, s1 = cfg.fuse_speed_rad_s
            k1 = cfg.sigma_acc_fast_factor - 1.0
            qn = fn.input("qn")
            for j in range(2):
                w = min(max((abs(float(self._x[2 + j])) - s0) / (s1 - s0), 0.0), 1.0)
                qn[j] = (1.0 + w * k1) * cfg.sigma_acc_rad_s2[j]
        if cfg.sigma_t_s > 0.0:      # a stamp error of sigma_t_s moves the position by dq * sigma_t_s
            rn[0:2] = np.sqrt(self._rn[0:2] ** 2 + (cfg.sigma_t_s * self._x[2:4]) ** 2)
        fn()
        lim = cfg.reset_innovation_rad
        if (abs(innov[0]) > lim or abs(innov[1]) > lim
                or not all(map(math.isfinite, x_out.tolist()))):
            return self._reinit(q, dqh)
        if abs(nis[0]) > cfg.gate_sigma or abs(nis[1]) > cfg.gate_sigma:
            self._gated += 1
            self.counters.gated += 1
            if self._gated > cfg.max_gated:
                return self._reinit(q, dqh)
            rn[0:2] = _IGNORE_SD
            fn()
        else:
            self._gated = 0
        if self._lag_state:
            self._x[...] = x_out[0:NX]
            self._P[...] = P_out[:NX, :NX]
            self._lag = float(x_out[NX])
            self._lag_var = float(P_out[NX, NX])
            self._P_cross = P_out[NX, :NX].copy()
            if not 0.0 <= self._lag <= cfg.max_lag_s:   # kept in range, decoupled there
                self._lag = min(max(self._lag, 0.0), cfg.max_lag_s)
                self._P_cross = None
            return False
        self._x[...] = x_out
        self._P[...] = P_out
        return False

    def _ekf_views(self, n: int) -> tuple[Any, ...]:
        """The EKF step of ``n`` substeps and views of its buffers, looked up once per ``n``:
        (fn, x, P (square, column-major view), tau, h, z, rn in; x, P (square view), innov,
        nis out)."""
        v = self._views.get(n)
        if v is None:
            fn = self._ekf_step(n)
            na = fn.input("x").size
            v = self._views[n] = (
                fn, fn.input("x"), fn.input("P").reshape((na, na), order="F"), fn.input("tau"),
                fn.input("h"), fn.input("z"), fn.input("rn"), fn.output("x_post"),
                fn.output("P_post").reshape((na, na), order="F"), fn.output("innov"),
                fn.output("nis"))
            if not (np.shares_memory(v[2], fn.input("P")) and np.shares_memory(v[8], fn.output("P_post"))):
                raise RuntimeError("EKF covariance views are copies")   # numpy would have copied
        return v

    def _build_steps(self) -> None:
        """Build every substep count a step up to ``gap_s`` can need now, not in the loop."""
        if self.config.method in ("kalman", "fused"):
            for n in range(1, math.ceil(self.config.gap_s / self._max_substep_s - 1e-9) + 1):
                self._ekf_step(n)

    def _ekf_step(self, n: int) -> BufferedFunction:
        """The EKF step of ``n`` substeps, its constant inputs set."""
        fn = self._fns.get(n)
        if fn is None:
            f = _ekf_lag_function(n) if self._lag_state else _ekf_function(n)
            fn = self._fns[n] = BufferedFunction(self._compiled.get(f.name(), f))
            self._set_constants(fn)
            fn.input("p")[...] = self._p
        return fn

    def _set_constants(self, fn: BufferedFunction) -> None:
        """The configured inputs of an EKF step: process noise, and the lag (or its random walk
        when the lag is a state)."""
        c = self.config
        fn.input("qn")[...] = c.sigma_acc_rad_s2
        fn.input("sa")[...] = c.sigma_age_s
        if self._lag_state:
            fn.input("lag_rate")[...] = c.sigma_lag_rate
        else:
            fn.input("lag")[...] = c.hw_lag_s

    def _reinit(self, q: np.ndarray, dqh: np.ndarray) -> bool:
        self.counters.resets += 1
        self._init(self._t if self._t is not None else 0.0, self._q_raw, q, dqh)
        return True


def fuse(dq_kalman: np.ndarray, dq_kinematic: np.ndarray, speeds: tuple[float, float]) -> np.ndarray:
    """Per joint: the Kalman velocity where the kinematic one's |dq| <= speeds[0] rad/s, the
    kinematic one above speeds[1], linear in between (arrays broadcast)."""
    w = np.clip((np.abs(dq_kinematic) - speeds[0]) / (speeds[1] - speeds[0]), 0.0, 1.0)
    return (1.0 - w) * dq_kalman + w * dq_kinematic


__all__ = ["EstimatorConfig", "VelocityEstimator", "METHODS", "NoiseMonitor", "fuse"]
