"""Identification before the first swing-up: the quick fit and the startup controller."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import dp_model
from dp_model.params import PARAM_NAMES
from dp_nmpc.interface import Mode
from dp_nmpc.startup import StartupConfig, hanging_modes_hz
from dp_sysid.quick_fit import fit_inverse_dynamics, regressor, timing_noise_sd


@pytest.mark.unit
def test_regressor_times_parameters_is_the_models_torque() -> None:
    """Y(q, dq, ddq) theta = tau where ddq is dp_model's forward dynamics for that tau."""
    rng = np.random.default_rng(3)
    p = dp_model.load_shipped().scaled(P1=1.1, P5=0.9, cf2=2.0)
    x = np.column_stack([rng.uniform(-3, 3, (50, 2)), rng.uniform(-8, 8, (50, 2))])
    tau = rng.uniform(-0.1, 0.1, (50, 2))
    ddq = np.array([np.asarray(dp_model.xdot(xi, ti, p)).reshape(-1)[2:]
                    for xi, ti in zip(x, tau, strict=True)])
    y1, y2 = regressor(x[:, :2], x[:, 2:], ddq)
    th = p.to_vector()
    np.testing.assert_allclose(y1 @ th, tau[:, 0], atol=1e-12)
    np.testing.assert_allclose(y2 @ th, tau[:, 1], atol=1e-12)


@pytest.mark.unit
def test_hanging_modes_agree_with_the_linearised_dynamics() -> None:
    p = dp_model.load_shipped()
    f = p.scaled(**{n: 0.0 for n in ("b1", "b2", "cf1", "cf2", "d1", "d2")})   # friction-free
    h = 1e-6
    a = np.zeros((4, 4))
    for j in range(4):
        e = np.zeros(4)
        e[j] = h
        a[:, j] = (np.asarray(dp_model.xdot(e, np.zeros(2), f)).reshape(-1)
                   - np.asarray(dp_model.xdot(-e, np.zeros(2), f)).reshape(-1)) / (2 * h)
    w = np.sort(np.abs(np.linalg.eigvals(a).imag))[::2] / (2 * math.pi)
    np.testing.assert_allclose(hanging_modes_hz(p), w, rtol=1e-6)


def _excited_states(p: dp_model.BaseParams, active: int, seconds: float = 2.0) -> tuple[np.ndarray, ...]:
    """(t, states (n, 4), u): an exact RK4 record of a two-sine torque on the ``active`` joint
    (command acts one sample late)."""
    dt = 0.0025
    n = int(seconds / dt)
    t = dt * np.arange(n)
    u = np.zeros((n, 2))
    u[:, active] = 0.02 * (np.sin(2 * math.pi * 1.7 * t) + np.sin(2 * math.pi * 2.9 * t + 1.0))
    applied = np.vstack([np.zeros((1, 2)), u[:-1]])
    x = np.asarray(dp_model.rollout(np.zeros(4), applied, dt, p, substeps=5))
    return t, x[:-1], u


def _excited(p: dp_model.BaseParams, active: int, seconds: float = 2.0) -> tuple[np.ndarray, ...]:
    """As ``_excited_states``, positions only."""
    t, x, u = _excited_states(p, active, seconds)
    return t, x[:, :2], u


@pytest.mark.unit
@pytest.mark.parametrize("robot_active", [0, 1])
def test_quick_fit_recovers_a_perturbed_cell(robot_active: int) -> None:
    prior = dp_model.load_shipped()
    true = prior.scaled(P1=0.9, P4=1.1, P5=0.92, P6=1.08)
    t, q, u = _excited(true, robot_active)
    fit = fit_inverse_dynamics(t, q, u, prior)
    got, want = fit.params.to_vector(), true.to_vector()
    for i, name in enumerate(PARAM_NAMES[:6]):
        # Noise-free: within 0.5 % (0.14 % measured); before the torque was looked up mid-step,
        # a grid an ulp before each sample took the torque a step late and P2 came out 2.3 % low.
        assert got[i] == pytest.approx(want[i], rel=0.005), name
    assert fit.latency_samples == pytest.approx(1.5)     # held one sample, then half a sample on average
    assert fit.residual_nm < 0.2 * fit.residual_prior_nm


@pytest.mark.unit
@pytest.mark.parametrize("robot_active", [0, 1])
def test_quick_fit_finds_viscous_friction_its_prior_puts_at_zero(robot_active: int) -> None:
    """Cell 203's b2 is 1e-6 N m s/rad, cell 202's 1.3e-4.  A prior SD relative to the prior's
    value pins b2 at zero, and cf2 takes up the viscous part (decision 0037: it cost the
    acrobot's hold on cell 202 most pushes); the SD's absolute floor lets the data move b2."""
    prior, true = dp_model.load_shipped(), dp_model.load_shipped("cell202")
    assert prior.values()["b2"] < 0.01 * true.values()["b2"]
    t, q, u = _excited(true, robot_active)
    got = fit_inverse_dynamics(t, q, u, prior).params.values()
    want = true.values()
    assert got["b2"] == pytest.approx(want["b2"], rel=0.25)
    assert got["cf2"] == pytest.approx(want["cf2"], rel=0.10)
    assert got["P4"] == pytest.approx(want["P4"], rel=0.005)
    pinned = fit_inverse_dynamics(t, q, u, prior, prior_sd_floor={"b1": 0.0, "b2": 0.0}).params.values()
    assert pinned["b2"] < 0.05 * want["b2"] and pinned["cf2"] > 1.2 * want["cf2"]


@pytest.mark.unit
def test_quick_fit_does_not_depend_on_where_rounding_puts_the_stamps() -> None:
    """The same record with its steps 1 ps shorter over 2 s: the fit's grid (the median step)
    then lands an ulp after each sample instead of before it, and the fit must not change
    (it did by 1-2 % when the torque was looked up at the grid point itself)."""
    prior = dp_model.load_shipped()
    true = prior.scaled(P3=1.1, P6=0.95)
    t, q, u = _excited(true, 1)
    shorter = t - 1e-12 * np.arange(len(t)) / len(t)
    a = fit_inverse_dynamics(t, q, u, prior).params.to_vector()
    b = fit_inverse_dynamics(shorter, q, u, prior).params.to_vector()
    np.testing.assert_allclose(a[:6], b[:6], rtol=1e-3)
    np.testing.assert_allclose(a[:6], true.to_vector()[:6], rtol=0.01)


@pytest.mark.unit
def test_quick_fit_of_a_record_that_starts_in_motion() -> None:
    """The record after its first 0.7 s (the part after the delay probe starts in motion): the
    low-pass's edge transients are left out, P1..P6 within 1 % (without that, 10-26 % off on
    the acrobot's excitation records)."""
    prior = dp_model.load_shipped()
    true = prior.scaled(P1=1.1, P4=0.9)
    t, q, u = _excited(true, 1, 2.5)
    k = int(0.7 / 0.0025)
    assert np.abs(np.diff(q[k - 1:k + 1, 1])).max() > 1e-3        # moving where it is cut
    fit = fit_inverse_dynamics(t[k:], q[k:], u[k:], prior)
    np.testing.assert_allclose(fit.params.to_vector()[:6], true.to_vector()[:6], rtol=0.01)


@pytest.mark.unit
def test_quick_fit_finds_a_measurement_delay_in_whole_samples() -> None:
    """Positions 4 samples old at their stamp: about 4 samples more loop delay, and the fit as
    without it (on an even grid a measurement delay and a torque lag are both a shift, and a
    slow excitation resolves their sum to about a sample)."""
    prior = dp_model.load_shipped()
    true = prior.scaled(P5=0.9)
    t, q, u = _excited(true, 0)
    late = np.vstack([np.repeat(q[:1], 4, axis=0), q[:-4]])
    fit = fit_inverse_dynamics(t, late, u, prior)
    assert abs(fit.latency_samples - 5.5) <= 1.0
    assert fit.params.P5 == pytest.approx(true.P5, rel=0.02)


@pytest.mark.unit
def test_quick_fit_keeps_no_delay_when_none_explains_more() -> None:
    """Pure torque noise on the record (no delay): the least delay is kept."""
    prior = dp_model.load_shipped()
    t, q, u = _excited(prior, 1)
    noisy = u + np.random.default_rng(0).normal(0.0, 0.01, u.shape) * (np.arange(2) == 1)
    assert fit_inverse_dynamics(t, q, noisy, prior).latency_samples == pytest.approx(1.5)


@pytest.mark.unit
def test_quick_fit_rejects_bad_input_naming_the_field() -> None:
    prior = dp_model.load_shipped()
    t, q, u = _excited(prior, 1, 0.5)
    q = q.copy()
    q[10, 0] = np.nan
    with pytest.raises(ValueError, match="q_rad"):
        fit_inverse_dynamics(t, q, u, prior)
    with pytest.raises(ValueError, match="u_nm"):
        fit_inverse_dynamics(t, q[:, :1] * 0, u, prior)
    with pytest.raises(ValueError, match="samples"):
        fit_inverse_dynamics(t[:30], np.zeros((30, 2)), u[:30], prior)
    with pytest.raises(ValueError, match="t_s must increase"):
        fit_inverse_dynamics(t[::-1], np.zeros_like(u), u, prior)


@pytest.mark.unit
def test_startup_rejects_a_fit_with_a_nearly_singular_mass_matrix() -> None:
    """A record of a cell whose mass matrix nearly vanishes with the elbow folded (P1 x 0.6,
    P2 x 1.1: smallest eigenvalue 0.07 x the prior's) is fitted as such; that model is rejected
    with the reason and the prior kept.  With the limit below the fit's ratio it is adopted."""
    from dp_nmpc.startup import fit_startup_record

    prior = dp_model.load_shipped()
    cell = prior.scaled(P1=0.6, P2=1.1)
    t, q, u = _excited(cell, 0)
    cfg = StartupConfig(max_change=1.0)
    rec, params, _ = fit_startup_record(t, q, u, "effort", prior, cfg, 0.0025)
    ratio = rec["min_inertia_ratio"]
    assert ratio == pytest.approx(cell.min_inertia() / prior.min_inertia(), abs=0.1)   # 0.13 fitted
    assert ratio < cfg.min_inertia_ratio
    assert not rec["adopt"] and "nearly singular mass matrix" in rec["reason"] and params is prior
    lower = StartupConfig(max_change=1.0, min_inertia_ratio=0.5 * ratio)
    rec2, params2, _ = fit_startup_record(t, q, u, "effort", prior, lower, 0.0025)
    assert rec2["adopt"] and params2 is not prior
    # a fit of a cell 10 % off in P1 passes the check
    t, q, u = _excited(prior.scaled(P1=0.9), 0)
    rec3, _, _ = fit_startup_record(t, q, u, "effort", prior, StartupConfig(), 0.0025)
    assert rec3["adopt"] and rec3["min_inertia_ratio"] > 0.8


@pytest.mark.unit
def test_startup_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="unknown"):
        StartupConfig.from_dict({"amplitude": 0.3})
    with pytest.raises(ValueError, match="odd"):
        StartupConfig(window=20)
    with pytest.raises(ValueError, match="ramp_s"):
        StartupConfig(excitation_s=0.5, ramp_s=0.3)
    with pytest.raises(ValueError):
        StartupConfig(torque_limit_nm=0.2)


@pytest.mark.closed_loop
def test_startup_identifies_a_cell_the_nominal_controller_fails_on() -> None:
    """Acrobot on a cell with P1 x 0.9: identify, re-scale, swing up; passive torque exactly 0."""
    from dp_bringup.closed_loop import run_closed_loop
    from dp_estimator import EstimatorConfig, VelocityEstimator
    from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
    from dp_nmpc.factory import build_controller

    nominal = dp_model.load_shipped()
    cell = nominal.scaled(P1=0.9)
    plant = SimPlant(SimPlantConfig.from_yaml(robot="acrobot", seed=1), cell)
    ctrl = build_controller("acrobot", "compliant", nominal, startup=True)
    log = run_closed_loop(plant, ctrl, 10.0, VelocityEstimator(EstimatorConfig()))
    rec = ctrl.record()
    ident = rec.adaptations[0]
    assert ident["kind"] == "startup" and ident["adopt"]
    assert ident["params"]["P1"] == pytest.approx(cell.P1, rel=0.03)
    n_id = int(round(ident["t"] / 0.0025))
    # the fit's torque is the measured effort, which the last sample does not have yet
    assert ident["torque_source"] == "effort"
    assert ident["samples"] == n_id - 1 and (log.mode[:n_id] == Mode.IDENTIFY.code).all()
    assert np.all(log.u[:, 0] == 0.0) and np.abs(log.u[:, 1]).max() <= 0.13
    e1, e2 = log.final_error()
    assert log.exception is None and e1 < 0.1 and e2 < 0.1
    assert np.abs(log.x_true[-1, 2:]).max() < 0.5
    # A reset keeps the identification: the next run swings up without exciting again.
    ctrl.reset()
    assert ctrl.identification is ident and ctrl.inner is not None


@pytest.mark.unit
@pytest.mark.parametrize("missing", [None, 7])
def test_effort_record_is_filed_by_sample_and_falls_back_when_one_is_missing(missing) -> None:
    """Each effort goes to the command two samples back; with one effort missing the fit uses
    the commands instead of every later effort shifted by a sample (a 20-sample excitation,
    too short to fit: the record still says what it used)."""
    from dp_nmpc.factory import build_controller

    ctrl = build_controller("pendubot", "compliant", dp_model.load_shipped(),
                            startup={"excitation_s": 0.0499, "ramp_s": 0.0})
    try:
        for k in range(1, 21):
            if k != missing:
                ctrl.observe_torque(k * 0.0025, [0.001 * k, 0.0])
            ctrl.feedback(k * 0.0025, np.zeros(4))
        assert len(ctrl._log_t) == 20
        if missing is None:
            t_s, _, e, source = ctrl._record()
            assert source == "effort" and len(t_s) == 18
            np.testing.assert_allclose(e[:, 0], 0.001 * np.arange(3, 21))
        k = 21
        while ctrl.identification is None and k < 400:      # the effort of sample 21, then the fit
            ctrl.observe_torque(k * 0.0025, [0.001 * k, 0.0])
            ctrl.feedback(k * 0.0025, np.zeros(4))
            k += 1
    finally:
        ctrl.close()
    rec = ctrl.identification
    assert rec is not None
    if missing is None:
        assert rec["torque_source"] == "effort" and rec["samples"] == 19
    else:
        assert rec["torque_source"] == "command" and rec["samples"] == 20


@pytest.mark.closed_loop
@pytest.mark.parametrize("source", ["effort", "command"])
def test_fit_on_the_measured_effort_is_unbiased_under_torque_noise(source: str) -> None:
    """Pendubot, P4 x 1.1, 10 mN m of torque noise and an 8-ms torque lag: fitted on the
    measured effort, the startup adopts P1..P6 within 1 % (0.2 % measured); fitted on its
    commands it cannot (the motion answers the noise the commands do not contain: 3-6 % off and
    the residual only halved, so it was not adopted; decision 0024)."""
    from dp_bringup.closed_loop import run_closed_loop
    from dp_estimator import EstimatorConfig, VelocityEstimator
    from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
    from dp_nmpc.factory import build_controller

    nominal = dp_model.load_shipped()
    cell = nominal.scaled(P4=1.1)
    plant = SimPlant(SimPlantConfig.from_yaml(robot="pendubot", seed=0, torque_noise_nm=0.01,
                                              torque_time_constant_s=0.008), cell)
    ctrl = build_controller("pendubot", "compliant", nominal, startup={"torque_source": source})
    try:
        run_closed_loop(plant, ctrl, 3.0, VelocityEstimator(EstimatorConfig()))
    finally:
        ctrl.close()
    ident = ctrl.identification
    assert ident is not None and ident["torque_source"] == source
    fit = np.array([ident["params"][f"P{i}"] for i in range(1, 7)])
    true = np.array([getattr(cell, f"P{i}") for i in range(1, 7)])
    if source == "effort":
        assert ident["adopt"]
        np.testing.assert_allclose(fit, true, rtol=0.01)
    else:
        assert not ident["adopt"] and np.abs(fit / true - 1.0).max() > 0.03, ident


@pytest.mark.unit
def test_torque_bound_keeps_four_noise_sds_below_the_platform_limit() -> None:
    from dp_nmpc.startup import torque_bound

    c = StartupConfig()
    assert c.torque_headroom_sd == 4.0 and c.min_torque_bound_nm == 0.10
    assert torque_bound(0.0, c) == 0.13 and torque_bound(0.005, c) == pytest.approx(0.13)
    assert torque_bound(0.0075, c) == pytest.approx(0.12) and torque_bound(0.01, c) == pytest.approx(0.11)
    assert torque_bound(0.02, c) == 0.10 and torque_bound(math.nan, c) == 0.13     # floor; unknown
    assert torque_bound(0.02, StartupConfig(torque_headroom_sd=0.0)) == 0.13          # off


@pytest.mark.closed_loop
@pytest.mark.parametrize("noise_nm", [0.0, 0.01])
def test_the_product_controller_leaves_headroom_for_the_identified_torque_noise(noise_nm: float) -> None:
    """The excitation's command -> effort residual measures the torque noise (10.1 mN m for a
    plant with 10); after the hand-over the driven joint's commands, the NMPC's and the brake's,
    stay within 0.15 - 4 x that, so the noise does not carry the measured effort past the
    platform's 0.15 N m (decision 0039).  Without noise the bound stays 0.13 N m."""
    from dp_bringup.closed_loop import run_closed_loop
    from dp_estimator import EstimatorConfig, VelocityEstimator
    from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
    from dp_nmpc.factory import build_controller

    nominal = dp_model.load_shipped()
    plant = SimPlant(SimPlantConfig.from_yaml(robot="pendubot", seed=2, torque_noise_nm=noise_nm),
                     nominal.scaled(P1=1.08))
    ctrl = build_controller("pendubot", "compliant", nominal)
    try:
        log = run_closed_loop(plant, ctrl, 8.0, VelocityEstimator(EstimatorConfig()))
    finally:
        ctrl.close()
    ident = ctrl.identification
    assert ident is not None and ident["effort_rms_nm"] == pytest.approx(noise_nm, rel=0.05, abs=1e-6)
    u = np.abs(log.u[log.t >= ctrl.inner.transitions[0]["t"] - 1e-9, 0])    # from the hand-over
    if noise_nm:
        bound = 0.15 - 4 * ident["effort_rms_nm"]
        assert ident["torque_bound_nm"] == pytest.approx(bound, rel=1e-12)
        assert u.max() <= bound + 1e-12, (u.max(), bound)
    else:
        assert "torque_bound_nm" not in ident
        bound = 0.13
    assert ctrl.inner.rti.config.main_torque_limit_nm == pytest.approx(bound, rel=1e-12)
    assert ctrl.inner.config.torque_limit_nm == pytest.approx(bound, rel=1e-12)        # the brake's
    assert ctrl.inner.brake_command(np.array([0.0, 0.0, 30.0, 0.0]))[0] == pytest.approx(-bound)
    assert plant.exception is None and np.all(log.u[:, 1] == 0.0)
    assert max(log.final_error()) < 0.1, log.final_error()          # and the swing-up still holds


@pytest.mark.closed_loop
@pytest.mark.parametrize("executor", ["thread", "process"])
def test_realtime_executor_hands_over_when_the_fit_is_done(executor: str) -> None:
    """executor: thread / process (real time): the loop brakes while the fit runs in a worker
    thread or child process (and the rebuild in a thread), then swings up with the result; the
    passive torque stays exactly 0.  The loop waits on the work in wall time (a lock-step loop
    would run ahead of it), bounded at 60 s."""
    import os
    import threading
    import time

    from dp_bringup.closed_loop import run_closed_loop
    from dp_estimator import EstimatorConfig, VelocityEstimator
    from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
    from dp_nmpc.factory import build_controller

    nominal = dp_model.load_shipped()
    plant = SimPlant(SimPlantConfig.from_yaml(robot="pendubot", seed=2), nominal.scaled(P5=0.9))
    ctrl = build_controller("pendubot", "compliant", nominal, startup={"executor": executor})
    est = VelocityEstimator(EstimatorConfig())
    worker_pid = (ctrl._procs.submit(os.getpid).result() if executor == "process"
                  else os.getpid())
    workers = {t for t in threading.enumerate() if t.name.startswith("startup-fit")}
    ctrl.reset()                     # as the composed chain's go_live does when the torque goes live
    try:
        run_closed_loop(plant, ctrl, 2.05, est)            # the excitation, and the work started
        assert ctrl.inner is None
        # the worker thread started with the controller (before a booking) is the one at work:
        # the run's reset did not replace it with one started at the excitation's end
        assert len(workers) == 1 and workers == {
            t for t in threading.enumerate() if t.name.startswith("startup-fit")}
        deadline, tau, passive = time.monotonic() + 60.0, np.zeros(2), []
        while ctrl.inner is None:
            assert time.monotonic() < deadline, "the startup fit never finished"
            s = plant.measure()
            q, dq = est.update(s.t, s.q, s.dq, tau)
            u, d = ctrl.step(s.t, np.concatenate([q, dq]))
            passive.append(float(u[1]))
            plant.step(u)
            tau = plant.tau_applied.copy()
            time.sleep(0.001)
        log = run_closed_loop(plant, ctrl, 6.0, est)
        rec = ctrl.record()
    finally:
        ctrl.close()
    ident = rec.adaptations[0]
    assert ident["executor"] == executor and ident["adopt"] and ident["cpu_s"] > 0.0
    assert (worker_pid != os.getpid()) == (executor == "process")
    assert ident["fit_cpu_s"] > 0.0 and ident["cpu_s"] >= ident["fit_cpu_s"]
    assert ident["params"]["P5"] == pytest.approx(nominal.P5 * 0.9, rel=0.03)
    assert rec.swing_ups >= 1 and np.all(log.u[:, 1] == 0.0) and not any(passive)
    assert log.exception is None


@pytest.mark.closed_loop
@pytest.mark.parametrize("compensate", [True, False])
def test_fit_restamps_a_measurement_delay_under_sample_time_jitter(compensate: bool) -> None:
    """Pendubot, P4 x 1.1, values 2 samples old, the real control run's step sequence (long
    steps up to 50 ms), samples as they come (no filter between): with the delay identified from
    command -> effort the record is re-stamped and P1..P6 come out within 1 % (0.4 % measured);
    left to the fit's own delay search P2 came out 10 % low, P6 6 % (decision 0028)."""
    from dp_bringup.closed_loop import run_closed_loop
    from dp_hardware_bridge.lockstep import PerfectEstimator
    from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
    from dp_nmpc.factory import build_controller

    nominal = dp_model.load_shipped()
    cell = nominal.scaled(P4=1.1)
    plant = SimPlant(SimPlantConfig.from_yaml(robot="pendubot", seed=1, velocity_noise_rad_s=0.0,
                                              measurement_latency_steps=2, jitter_replay="cell202"),
                     cell)
    ctrl = build_controller("pendubot", "compliant", nominal, startup={"compensate_delay": compensate})
    try:
        run_closed_loop(plant, ctrl, 3.0, PerfectEstimator())
    finally:
        ctrl.close()
    ident = ctrl.identification
    fit = np.array([ident["params"][f"P{i}"] for i in range(1, 7)])
    true = np.array([getattr(cell, f"P{i}") for i in range(1, 7)])
    if compensate:
        assert ident["measurement_delay_samples"] == 2 and ident["restamp_samples"] == 2, ident
        assert ident["adopt"], ident
        np.testing.assert_allclose(fit, true, rtol=0.01)
    else:
        assert np.abs(fit / true - 1.0).max() > 0.05, ident


@pytest.mark.closed_loop
@pytest.mark.parametrize("measurement, command", [(1, 1), (0, 2)])
def test_a_one_sample_delay_is_restamped_only_where_the_values_are_late(measurement: int,
                                                                        command: int) -> None:
    """Pendubot, P4 x 1.1, stamps with 0.2 ms of Gaussian jitter (as cell 204): one sample of
    loop delay beyond the nominal, either in the measurement or in the command.  The command ->
    effort record sees the same delay both times; the fit re-stamped by 0 and by 1 sample tells
    them apart, and keeps the values' own stamps (decision 0032; 2 samples are tried too, decision
    0034).  P1..P6 within 0.3 % both
    times; without the search the late-values case came out up to 5 % off (P2, P5, P6)."""
    from dp_bringup.closed_loop import run_closed_loop
    from dp_hardware_bridge.lockstep import PerfectEstimator
    from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
    from dp_nmpc.factory import build_controller

    nominal = dp_model.load_shipped()
    cell = nominal.scaled(P4=1.1)
    plant = SimPlant(SimPlantConfig.from_yaml(robot="pendubot", seed=2, velocity_noise_rad_s=0.0,
                                              measurement_latency_steps=measurement,
                                              command_latency_steps=command, jitter_s=2.0e-4), cell)
    ctrl = build_controller("pendubot", "compliant", nominal)
    try:
        run_closed_loop(plant, ctrl, 3.0, PerfectEstimator())
    finally:
        ctrl.close()
    ident = ctrl.identification
    assert ident["measurement_delay_samples"] == 1, ident
    res = ident["restamp_residuals_nm"]
    assert set(res) == {"0", "1", "2"}           # 0..delay, and one more (decision 0034)
    assert ident["restamp_samples"] == measurement
    assert res[str(measurement)] < 0.9 * res[str(1 - measurement)], res
    fit = np.array([ident["params"][f"P{i}"] for i in range(1, 7)])
    true = np.array([getattr(cell, f"P{i}") for i in range(1, 7)])
    assert ident["adopt"], ident
    np.testing.assert_allclose(fit, true, rtol=0.01)


@pytest.mark.closed_loop
def test_a_delay_the_torque_lag_hides_is_found_by_the_restamp_search() -> None:
    """A combined draw (the Monte Carlo's diagnosis seed 3, pendubot trial 82): values 2 samples
    late, a 9.5-ms torque lag, the real run's sample times x 0.63, model and friction errors.
    The command -> effort record proves only 1 sample of delay (the lag explains the rest).
    Re-stamped by 1 the fit is unphysical or moves P1 by 53 % (noise seeds differ), and the
    prior is kept; on these jittered stamps the search also fits 2 and 3 samples, picks 2, whose
    residual is 100x lower than 1's where both exist, and that fit is within 1 % (decision 0034)."""
    from dp_bringup import robustness as rb
    from dp_bringup.closed_loop import run_closed_loop
    from dp_estimator import EstimatorConfig, VelocityEstimator
    from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
    from dp_nmpc.factory import build_controller

    nominal = dp_model.load_shipped()
    draw = {"P1": 1.0936, "P2": 1.0663, "P3": 1.1329, "P4": 0.9154, "P5": 1.0338, "P6": 0.9697,
            "friction": 1.5073, "velocity_noise_rad_s": 0.0006, "torque_noise_nm": 0.0036,
            "torque_time_constant_s": 0.0095, "measurement_delay_steps": 2, "velocity_lag_s": 0.0043,
            "jitter_scale": 0.6279, "jitter_start": 260}
    cell, over = rb.plant_setup(draw, nominal)
    idents = {}
    for extra in (None, 0):                              # None: the shipped settings
        plant = SimPlant(SimPlantConfig.from_yaml(robot="pendubot", seed=82, **over), cell)
        knobs = {} if extra is None else {"restamp_extra_jittered_samples": extra}
        ctrl = build_controller("pendubot", "compliant", nominal, startup=knobs)
        try:
            run_closed_loop(plant, ctrl, 3.2, VelocityEstimator(EstimatorConfig()))
        finally:
            ctrl.close()
        idents[extra] = ctrl.identification
    found, old = idents[None], idents[0]
    assert set(old["restamp_residuals_nm"]) == {"1"} and not old["adopt"], old
    assert found["restamp_samples"] == 2 and found["measurement_delay_samples"] == 2, found
    res = found["restamp_residuals_nm"]                 # None: that stamping's fit was unphysical
    assert set(res) == {"1", "2", "3"}, res            # jittered stamps: two samples beyond
    assert res["1"] is None or res["2"] < 0.1 * res["1"], res
    assert found["adopt"], found
    fit = np.array([found["params"][f"P{i}"] for i in range(1, 7)])
    true = np.array([getattr(cell, f"P{i}") for i in range(1, 7)])
    np.testing.assert_allclose(fit, true, rtol=0.01)


@pytest.mark.closed_loop
def test_a_probe_delay_too_long_does_not_hide_the_true_one_from_the_search() -> None:
    """A Monte Carlo draw without torque noise (diagnosis seed 3, pendubot trial 1, ablated by
    ``--mc-nominal torque_noise``): values 1 sample late, a 3.6-ms torque lag off the transport's
    2.5-ms grid. Mid-excitation the probe proves 2 samples; the whole record proves 1. The
    re-stamp search started at the probe's 2, and all of 2..4 left a biased fit (P 22 % low,
    residual 0.4-0.7 x the prior's: the prior kept). It starts at the smaller delay now, and
    re-stamped by 1 the fit is within 1 % (decision 0063)."""
    from dp_bringup import robustness as rb
    from dp_bringup.closed_loop import run_closed_loop
    from dp_estimator import EstimatorConfig, VelocityEstimator
    from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
    from dp_nmpc.factory import build_controller

    nominal = dp_model.load_shipped()
    draw = {"P1": 0.9585, "P2": 1.0442, "P3": 1.0127, "P4": 0.9765, "P5": 0.9863, "P6": 0.9958,
            "friction": 1.4644, "velocity_noise_rad_s": 0.084, "torque_time_constant_s": 0.00364,
            "measurement_delay_steps": 1, "velocity_lag_s": 0.0038, "jitter_scale": 0.9642,
            "jitter_start": 2619}
    cell, over = rb.plant_setup(draw, nominal)
    plant = SimPlant(SimPlantConfig.from_yaml(robot="pendubot", seed=2046626563, **over), cell)
    ctrl = build_controller("pendubot", "compliant", nominal)
    try:
        run_closed_loop(plant, ctrl, 3.2, VelocityEstimator(EstimatorConfig()))
    finally:
        ctrl.close()
    ident = ctrl.identification
    assert ctrl._probe_delay == 2, ctrl._probe_delay     # the case: the probe proved too much
    res = ident["restamp_residuals_nm"]
    assert set(res) == {"1", "2", "3", "4"}, res
    assert res["1"] < 0.1 * min(res[k] for k in ("2", "3", "4")), res
    assert ident["restamp_samples"] == 1 and ident["measurement_delay_samples"] == 1, ident
    assert ident["adopt"], ident
    fit = np.array([ident["params"][f"P{i}"] for i in range(1, 7)])
    true = np.array([getattr(cell, f"P{i}") for i in range(1, 7)])
    np.testing.assert_allclose(fit, true, rtol=0.01)


@pytest.mark.closed_loop
def test_acrobot_excitation_brakes_at_the_guard_and_fits_the_whole_record() -> None:
    """Acrobot, P6 x 1.1: the elbow sticks, the amplitude grows, and breaking free it overshoots
    the 25 rad/s guard (at about 0.7 s on every cell).  The excitation brakes, halves its
    amplitude and goes on: the record covers the full 2 s, no |dq| reached the 35 rad/s abort, and
    P1..P6 come out within 1 % (the 0.7 s that ended at the guard left P3 1-9 % off;
    decision 0029)."""
    from dp_bringup.closed_loop import run_closed_loop
    from dp_estimator import EstimatorConfig, VelocityEstimator
    from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
    from dp_nmpc.factory import build_controller

    nominal = dp_model.load_shipped()
    cell = nominal.scaled(P6=1.1)
    plant = SimPlant(SimPlantConfig.from_yaml(robot="acrobot", seed=3), cell)
    ctrl = build_controller("acrobot", "compliant", nominal, startup=True)
    try:
        log = run_closed_loop(plant, ctrl, 2.4, VelocityEstimator(EstimatorConfig()))
    finally:
        ctrl.close()
    ident = ctrl.identification
    assert ident is not None and ident["adopt"], ident
    assert ident["guard_brakes"] >= 1
    assert ident["samples"] >= int(ctrl.config.excitation_s / 0.0025) - 2
    excite = log.mode == Mode.IDENTIFY.code
    assert np.abs(log.x_true[excite, 2:]).max() < ctrl.config.abort_rad_s
    fit = np.array([ident["params"][f"P{i}"] for i in range(1, 7)])
    np.testing.assert_allclose(fit, [getattr(cell, f"P{i}") for i in range(1, 7)], rtol=0.01)
    assert np.all(log.u[:, 0] == 0.0) and np.abs(log.u[:, 1]).max() <= 0.13


@pytest.mark.closed_loop
def test_fit_after_the_delay_probe_starts_in_motion() -> None:
    """Acrobot, P4 x 1.1, values 3 samples old: the probe at 0.8 s re-stamps, and the fit uses
    only the record after it, which starts mid-swing.  The low-pass's edge transients are left
    out: P1..P6 within 1 % (10-26 % off with them in)."""
    from dp_bringup.closed_loop import run_closed_loop
    from dp_estimator import EstimatorConfig, VelocityEstimator
    from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
    from dp_nmpc.factory import build_controller

    nominal = dp_model.load_shipped()
    cell = nominal.scaled(P4=1.1)
    plant = SimPlant(SimPlantConfig.from_yaml(robot="acrobot", seed=4, measurement_latency_steps=3),
                     cell)
    ctrl = build_controller("acrobot", "compliant", nominal, startup=True)
    try:
        run_closed_loop(plant, ctrl, 3.2, VelocityEstimator(EstimatorConfig()))
    finally:
        ctrl.close()
    ident = ctrl.identification
    assert ident is not None and ident["restamp_samples"] == 3, ident
    probe_samples = int(ctrl.config.delay_probe_s / 0.0025)
    assert ident["samples"] <= int(ctrl.config.excitation_s / 0.0025) + 1   # only after the probe
    assert ident["adopt"], ident
    fit = np.array([ident["params"][f"P{i}"] for i in range(1, 7)])
    np.testing.assert_allclose(fit, [getattr(cell, f"P{i}") for i in range(1, 7)], rtol=0.01)
    assert probe_samples > 0


@pytest.mark.unit
def test_lockstep_and_composed_chain_hand_the_raw_positions_to_the_startup() -> None:
    """The lock-step loop and the composed chain give the startup each sample's measured
    positions before its feedback: the excitation record holds those, not the estimator's."""
    from dp_bringup.control_chain import ControlChain
    from dp_estimator import EstimatorConfig, VelocityEstimator
    from dp_hardware_bridge.lockstep import run_lockstep
    from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
    from dp_hardware_bridge.supervisor import SafetySupervisor, SupervisorConfig
    from dp_nmpc.factory import build_controller

    nominal = dp_model.load_shipped()
    plant = SimPlant(SimPlantConfig.from_yaml(robot="pendubot", seed=0), nominal)
    ctrl = build_controller("pendubot", "compliant", nominal, startup=True)
    try:
        log = run_lockstep(plant, ctrl, 0.5, VelocityEstimator(EstimatorConfig()))
        np.testing.assert_array_equal(np.array(ctrl._log_q), log.q_meas)
        assert np.abs(log.q_meas - log.x_est[:, :2]).max() > 0.0    # the two do differ
    finally:
        ctrl.close()
    ctrl = build_controller("pendubot", "compliant", nominal, startup=True)
    sup = SafetySupervisor(SupervisorConfig(robot="pendubot", control_period_s=0.0025))
    chain = ControlChain(VelocityEstimator(EstimatorConfig()), ctrl, sup, wall_s=lambda: 0.0)
    try:
        chain.go_live()
        raw = [np.array([0.001 * k, -0.003 * k]) for k in range(1, 11)]
        for k, q in enumerate(raw, start=1):
            chain.answer(k * 2_500_000, q, [0.0, 0.0], [0.0, 0.0])
        np.testing.assert_array_equal(np.array(ctrl._log_q), np.array(raw))
    finally:
        ctrl.close()


def _excited_with_missed_samples(p: dp_model.BaseParams, active: int, missed: float, seed: int,
                                 seconds: float = 2.0) -> tuple[np.ndarray, ...]:
    """As ``_excited``, on a loaded machine: each 2.5-ms slot is missed with probability
    ``missed`` (the sample comes one slot later, and the torque answering the sample before is
    held over both), exact RK4 over each actual step."""
    dt, rng = 0.0025, np.random.default_rng(seed)
    slots = np.flatnonzero(rng.random(int(seconds / dt)) >= missed)
    t = dt * slots
    u = np.zeros((len(t), 2))
    u[:, active] = 0.02 * (np.sin(2 * math.pi * 1.7 * t) + np.sin(2 * math.pi * 2.9 * t + 1.0))
    x, q = np.zeros(4), [np.zeros(2)]
    for k in range(1, len(t)):
        # as in _excited: the command answering sample k - 2 acts over the step before sample k
        held = u[k - 2] if k >= 2 else np.zeros(2)
        x = np.asarray(dp_model.rollout(x, held[None, :], float(t[k] - t[k - 1]), p, substeps=5))[-1]
        q.append(x[:2].copy())
    return t, np.array(q), u


@pytest.mark.unit
def test_quick_fit_keeps_the_equations_beside_a_missed_sample() -> None:
    """One slot in 14 missed (as beside two CPU-bound processes): the cubic spline bridges a 5-ms
    step, so its equations stay in and the fit is as good as on an even record.  Leaving out
    everything within 12 samples of every step over 1.5 periods (the rule before decision 0044)
    kept under a third of them; a step of several periods is still left out."""
    prior = dp_model.load_shipped()
    true = prior.scaled(P1=0.9, P4=1.1, P5=0.92, P6=1.08)
    t, q, u = _excited_with_missed_samples(true, 0, 0.07, seed=1)
    assert (np.diff(t) > 0.004).sum() > 40
    fit = fit_inverse_dynamics(t, q, u, prior)
    np.testing.assert_allclose(fit.params.to_vector()[:6], true.to_vector()[:6], rtol=0.01)
    old = fit_inverse_dynamics(t, q, u, prior, long_step=1.5)
    assert sum(old.samples) < 0.33 * sum(fit.samples)
    gap = np.concatenate([t[:400], t[404:]])          # a 12.5-ms gap: left out with its neighbours
    gapped = fit_inverse_dynamics(gap, np.delete(q, range(400, 404), axis=0),
                                  np.delete(u, range(400, 404), axis=0), prior)
    assert sum(gapped.samples) < sum(fit.samples) - 20
    with pytest.raises(ValueError, match="long_step"):
        fit_inverse_dynamics(t, q, u, prior, long_step=1.0)


def _excited_aged(p: dp_model.BaseParams, active: int, age_max_s: float, seed: int,
                  seconds: float = 2.0) -> tuple[np.ndarray, ...]:
    """As ``_excited``, each reading older than its stamp by an age ~ U(0, ``age_max_s``) shared
    by both joints: positions by cubic Hermite over the step before, as ``SimPlant`` does."""
    t, x, u = _excited_states(p, active, seconds)
    dt, n = t[1] - t[0], len(t)
    a = np.random.default_rng(seed).uniform(0.0, age_max_s, n)
    a[0] = 0.0
    s = (1.0 - a / dt)[:, None]
    xa = np.vstack([x[:1], x[:-1]])
    q = ((2 * s**3 - 3 * s**2 + 1) * xa[:, :2] + (s**3 - 2 * s**2 + s) * dt * xa[:, 2:]
         + (3 * s**2 - 2 * s**3) * x[:, :2] + (s**3 - s**2) * dt * x[:, 2:])
    return t, q, u, x


@pytest.mark.unit
@pytest.mark.parametrize("active", [0, 1])
def test_quick_fit_under_a_reading_age_narrows_its_band(active: int) -> None:
    """Readings up to 2.5 ms older than their stamps (SD 0.72 ms), P1 x 1.05: the timing noise
    their positions imply is measured within 15 % (0.75-0.78 ms; exact readings 1e-6 ms), and
    the fit takes the 5-Hz band. At 12 Hz it explained too little to be adopted (residual 0.42-0.57
    x the prior's) and missed P1..P6 by 3.5-7.7 %; at 5 Hz 0.09-0.12 x and within 2.2 %
    (decision 0051)."""
    prior = dp_model.load_shipped()
    true = prior.scaled(P1=1.05)
    t, q, u, x = _excited_aged(true, active, 2.5e-3, seed=1)
    sd, n = timing_noise_sd(t, q)
    assert n > 300 and sd == pytest.approx(2.5e-3 / math.sqrt(12.0), rel=0.15)
    assert timing_noise_sd(t, x[:, :2])[0] < 1e-5
    wide = fit_inverse_dynamics(t, q, u, prior)
    fit = fit_inverse_dynamics(t, q, u, prior, aged_band_hz=5.0)
    assert (wide.band_hz, fit.band_hz) == (12.0, 5.0) and fit.timing_sd_s == sd
    gate = StartupConfig().min_improvement

    def err(f: object) -> float:
        return float(np.abs(f.params.to_vector()[:6] / true.to_vector()[:6] - 1.0).max())

    assert wide.residual_nm > gate * wide.residual_prior_nm and err(wide) > 0.03
    assert fit.residual_nm < 0.5 * gate * fit.residual_prior_nm and err(fit) < 0.025
    exact = fit_inverse_dynamics(t, x[:, :2], u, prior, aged_band_hz=5.0)
    assert exact.band_hz == 12.0, "exact readings keep the wide band"
    with pytest.raises(ValueError, match="no usable equations"):
        fit_inverse_dynamics(t, np.zeros_like(q), u, prior)     # at rest: nothing to fit
    with pytest.raises(ValueError, match="q_rad"):
        timing_noise_sd(t, q[:, 0])
    with pytest.raises(ValueError, match="increase"):
        timing_noise_sd(t[::-1], q)


@pytest.mark.data
@pytest.mark.closed_loop
def test_the_real_cells_readings_take_the_narrow_band() -> None:
    """On the real closed-loop run (cell 202, 400 Hz) the positions imply a timing noise of 0.92
    ms (1.01 ms in its first 2 s, an excitation's length): above ``aged_timing_sd_s``, so the real
    cell's startup fit takes ``aged_band_hz``.  The threshold was set from simulated records
    only (exact stamps at most 0.08 ms; decision 0051)."""
    from conftest import need_cell202

    from dp_estimator.evaluation import load_closed_loop_runs

    runs = load_closed_loop_runs(need_cell202())
    if not runs:
        pytest.skip(f"no ctrlrun_*.npz in {need_cell202()}")
    limit = StartupConfig().aged_timing_sd_s
    for rec in runs:
        k = int(np.searchsorted(rec.t, rec.t[0] + 2.0))
        for t, q in ((rec.t, rec.q), (rec.t[:k], rec.q[:k])):
            sd, n = timing_noise_sd(t, q)
            assert n >= 50 and sd > 2.0 * limit, (rec.name, len(t), sd, n)


@pytest.mark.closed_loop
def test_startup_under_a_reading_age_adopts_a_cell_5_percent_off() -> None:
    """The product's startup on a pendubot cell with P1 x 1.05 whose readings are up to 2.5 ms
    old (``SimPlant.reading_age_max_s``): the record's timing noise is seen, the fit takes the
    5-Hz band and is adopted, P1..P6 within 3 %.  With the 12-Hz band alone it kept the prior
    (residual 0.39-0.59 x the prior's, seeds 0 and 1; decision 0051)."""
    from dp_bringup.closed_loop import run_closed_loop
    from dp_estimator import EstimatorConfig, VelocityEstimator
    from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
    from dp_nmpc.factory import build_controller

    nominal = dp_model.load_shipped()
    cell = nominal.scaled(P1=1.05)
    idents = {}
    for aged in (5.0, 0.0):
        plant = SimPlant(SimPlantConfig.from_yaml(robot="pendubot", seed=0, reading_age_max_s=0.0025), cell)
        ctrl = build_controller("pendubot", "compliant", nominal, startup={"aged_band_hz": aged})
        try:
            run_closed_loop(plant, ctrl, 3.2, VelocityEstimator(EstimatorConfig()))
        finally:
            ctrl.close()
        idents[aged] = ctrl.identification
    ident, wide = idents[5.0], idents[0.0]
    assert ident["fit_band_hz"] == 5.0 and ident["timing_sd_s"] > 5e-4, ident
    assert ident["adopt"], ident
    fit = np.array([ident["params"][f"P{i}"] for i in range(1, 7)])
    np.testing.assert_allclose(fit, [getattr(cell, f"P{i}") for i in range(1, 7)], rtol=0.03)
    assert wide["fit_band_hz"] == 12.0 and not wide["adopt"], wide


@pytest.mark.unit
def test_the_fit_workers_warm_up_imports_what_the_fit_imports() -> None:
    """In a fresh interpreter, after ``_warm_up_fit`` a real fit imports nothing more: its first
    fit no longer pays SciPy's imports (0.8-0.9 s of CPU in the dry runs beside two burners,
    after the excitation, while the loop brakes and waits)."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from dp_nmpc.startup import _warm_up_fit\n"
        "_warm_up_fit()\n"
        "before = set(sys.modules)\n"
        f"sys.path.insert(0, {str(Path(__file__).parent)!r})\n"
        "from test_startup import _excited\n"
        "import dp_model\n"
        "from dp_sysid.quick_fit import fit_inverse_dynamics\n"
        "p = dp_model.load_shipped()\n"
        "t, q, u = _excited(p.scaled(P1=1.1), 0)\n"
        "fit_inverse_dynamics(t, q, u, p)\n"
        "new = sorted(m for m in set(sys.modules) - before if m.startswith('scipy'))\n"
        "print(new)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout
