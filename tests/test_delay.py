"""Measurement delay: identified from command -> effort, predicted away (dp_nmpc/delay.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import dp_model
from dp_nmpc.delay import NOMINAL_SHIFT, StatePredictor, estimate_transport, lag_response

PERIOD = 0.0025


def _excitation(n: int = 800) -> np.ndarray:
    t = np.arange(n) * PERIOD
    return 0.04 * (np.sin(2 * math.pi * 1.7 * t) + np.sin(2 * math.pi * 2.9 * t + 1.0))


def _effort(u: np.ndarray, delay: int, lag_s: float, noise_nm: float, seed: int = 0) -> np.ndarray:
    """Effort as received: the response to the command 2 + delay samples back, plus noise."""
    y = lag_response(u, lag_s, PERIOD)
    s = NOMINAL_SHIFT + delay
    e = np.full_like(u, np.nan)
    e[s:] = y[:-s]
    return e + noise_nm * np.random.default_rng(seed).standard_normal(len(u))


@pytest.mark.unit
def test_lag_response_is_the_mean_of_the_exact_first_order_response() -> None:
    """Against the exact solution y(t) = u + (y0 - u) exp(-t / T), averaged over each period by
    a fine midpoint rule."""
    u = _excitation(200)
    tc = 0.012
    got = lag_response(u, tc, PERIOD)
    s = (np.arange(4000) + 0.5) / 4000 * PERIOD
    y0, ref = 0.0, np.empty_like(u)
    for k, uk in enumerate(u):
        ref[k] = np.mean(uk + (y0 - uk) * np.exp(-s / tc))
        y0 = uk + (y0 - uk) * math.exp(-PERIOD / tc)
    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-12)
    np.testing.assert_array_equal(lag_response(u, 0.0, PERIOD), u)


@pytest.mark.unit
@pytest.mark.parametrize(("delay", "lag_s"), [(0, 0.0), (3, 0.0), (8, 0.0), (0, 0.02), (0, 0.025),
                                              (4, 0.01), (6, 0.0075)])
def test_estimate_transport_separates_delay_from_torque_lag(delay: int, lag_s: float) -> None:
    """Noise-free: the whole-sample delay exactly and the lag to 2.5 ms, together or alone (a
    20-25 ms lag is not taken for an 8-10-sample delay: both shift the response about as much)."""
    u = _excitation()
    tr = estimate_transport(u, _effort(u, delay, lag_s, 0.0), PERIOD)
    assert tr.delay_samples == delay, tr
    assert tr.lag_s == pytest.approx(lag_s, abs=0.0026), tr
    assert tr.rms_nm < 1e-9 and (tr.rms_nominal_nm > 1e-5 or delay == 0)


@pytest.mark.unit
@pytest.mark.parametrize(("delay", "lag_s"), [(0, 0.0), (3, 0.0), (8, 0.0), (0, 0.0085), (0, 0.025),
                                              (2, 0.0075), (6, 0.0075)])
@pytest.mark.parametrize("seed", range(3))
def test_estimate_transport_under_noise_proves_a_lower_bound(delay: int, lag_s: float,
                                                             seed: int) -> None:
    """Under 5 mN m of effort noise a lag of one period and a delay of one sample fit about
    equally: the delay returned is never more than the true one (a torque lag is not predicted
    away as a delay), and delay + lag / period stays within a sample of the truth."""
    u = _excitation()
    tr = estimate_transport(u, _effort(u, delay, lag_s, 0.005, seed=seed), PERIOD)
    assert tr.delay_samples <= delay, tr
    assert abs(tr.delay_samples + tr.lag_s / PERIOD - (delay + lag_s / PERIOD)) <= 1.0, tr


@pytest.mark.unit
def test_estimate_transport_compares_only_where_a_shift_in_samples_is_one_in_time() -> None:
    """One sample in 12 comes a slot late (a loaded machine).  Across such a step a shift in
    samples spans another time, and what the effort shows there depends on where in its cycle
    the cell was; here the four samples after each long step report the command two samples
    further back (on a fake-client record beside two burners, the samples near long steps
    favoured a shift one longer, and the others the true one clearly).  Told the stamps, the
    estimate compares only the samples with no long step among their last 12 and finds no
    delay; without them it takes the disturbed samples for one (decision 0044)."""
    rng = np.random.default_rng(4)
    n = 1200
    steps = np.where(rng.random(n - 1) < 1.0 / 12.0, 2 * PERIOD, PERIOD)
    t = np.concatenate([[0.0], np.cumsum(steps)])
    u = 0.04 * (np.sin(2 * math.pi * 1.7 * t) + np.sin(2 * math.pi * 2.9 * t + 1.0))
    e = _effort(u, 0, 0.0, 0.0)
    for k in np.flatnonzero(steps > 1.5 * PERIOD) + 1:
        e[k:k + 4] = _effort(u, 2, 0.0, 0.0)[k:k + 4]
    assert estimate_transport(u, e, PERIOD).delay_samples == 1
    told = estimate_transport(u, e, PERIOD, t_s=t)
    assert told.delay_samples == 0 and told.rms_nm < 1e-12, told
    even = np.arange(n) * PERIOD                    # regular stamps: the same as without them
    assert estimate_transport(u, e, PERIOD, t_s=even) == estimate_transport(u, e, PERIOD)
    with pytest.raises(ValueError, match="stamps"):
        estimate_transport(u, e, PERIOD, t_s=t[:-1])


@pytest.mark.unit
def test_estimate_transport_rejects_bad_input() -> None:
    u = _excitation(100)
    with pytest.raises(ValueError, match="differ"):
        estimate_transport(u, u[:-1], PERIOD)
    with pytest.raises(ValueError, match="usable samples"):
        estimate_transport(u, np.full_like(u, np.nan), PERIOD)


@pytest.mark.unit
def test_state_predictor_matches_the_plant() -> None:
    """m periods of the model from x(t - m) with the torques applied meanwhile land on the
    simulated plant's state (its own integrator: 5 RK4 substeps per period)."""
    from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig

    p = dp_model.load_shipped()
    plant = SimPlant(SimPlantConfig.from_yaml(robot="pendubot", seed=0), p)
    plant.x = np.array([0.4, -0.3, 2.0, -1.0])
    x0 = plant.x.copy()
    taus = []
    for k in range(6):
        u = np.array([0.05 * math.sin(k), 0.0])
        plant.step(u)
        taus.append(plant.tau_applied.copy())
    pred = StatePredictor(p, PERIOD).predict(x0, taus)
    np.testing.assert_allclose(pred, plant.x, atol=1e-5)
    assert np.abs(x0 - plant.x).max() > 0.01              # it did move
    bad = StatePredictor(p, PERIOD).predict(np.array([0.0, 0.0, np.nan, 0.0]), taus)
    assert np.isnan(bad[2])                       # nothing invented for a bad state


@pytest.mark.unit
def test_state_predictor_over_a_long_step_matches_the_plant_held_through_it() -> None:
    """One 50-ms step (a stall: the platform holds the command) predicted in periods' worth of
    RK4 lands where the plant, stepped 20 periods under that torque, does; and equals the
    predictor rolled one period at a time."""
    from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig

    p = dp_model.load_shipped()
    plant = SimPlant(SimPlantConfig.from_yaml(robot="pendubot", seed=0), p)
    u = np.array([0.04, 0.0])
    plant.x = np.array([0.4, -0.3, 2.0, -1.0])
    plant.step(u)                                    # the command latency: u acts from here on
    x0 = plant.x.copy()
    for _ in range(20):
        plant.step(u)
        np.testing.assert_allclose(plant.tau_applied, u)
    pred = StatePredictor(p, PERIOD)
    one = pred.predict(x0, [u], [20 * PERIOD])
    np.testing.assert_allclose(one, plant.x, atol=1e-4)
    np.testing.assert_allclose(one, pred.predict(x0, [u] * 20), atol=1e-9)
    assert np.abs(one - x0).max() > 0.05                      # it did move
    np.testing.assert_allclose(pred.predict(x0, [u, u], [PERIOD, PERIOD]), pred.predict(x0, [u, u]),
                               atol=1e-12)                  # even steps: as before


@pytest.mark.unit
def test_a_short_delay_is_predicted_only_across_a_stall() -> None:
    """A state re-stamped by 1 sample is used as it is while it is one period old (the loop
    tolerates that, decision 0026), and rolled over the stall's 50 ms when a stall made it that
    old (decision 0055), with the torque the platform held."""
    from dp_nmpc.factory import build_controller

    p = dp_model.load_shipped()
    ctrl = build_controller("pendubot", "compliant", p)
    try:
        ctrl._predictor, ctrl._delay, ctrl._stalls_only = StatePredictor(p, PERIOD), 1, True
        u_old, u_held = np.array([0.01, 0.0]), np.array([0.03, 0.0])
        ctrl._sent.extend([u_old, u_held])                  # answers to samples k-2, k-1
        x = np.array([math.pi - 0.2, 0.1, 1.0, -0.5])
        ctrl._sent_t.extend([1.0 - PERIOD, 1.0])            # stamps of samples k-2, k-1
        np.testing.assert_array_equal(ctrl._now(1.0 + PERIOD, x), x)
        np.testing.assert_allclose(ctrl._now(1.05, x),
                                   StatePredictor(p, PERIOD).predict(x, [u_old], [0.05]), atol=1e-12)
    finally:
        ctrl.close()


@pytest.mark.closed_loop
def test_pendubot_swings_up_under_a_20ms_measurement_delay() -> None:
    """8 samples of measurement delay, the top of the grid's delay family: the startup identifies
    them from the excitation and the state predictor makes the first swing-up hold; without the
    predictor it does not (at 6 samples, since decision 0064's estimator, it does)."""
    from dp_bringup.closed_loop import run_closed_loop
    from dp_estimator import EstimatorConfig, VelocityEstimator
    from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
    from dp_nmpc.factory import build_controller

    nominal = dp_model.load_shipped()
    upright = {}
    for compensate in (True, False):
        plant = SimPlant(SimPlantConfig.from_yaml(robot="pendubot", seed=4, measurement_latency_steps=8),
                         nominal)
        ctrl = build_controller("pendubot", "compliant", nominal,
                                startup={"compensate_delay": compensate})
        try:
            log = run_closed_loop(plant, ctrl, 10.0, VelocityEstimator(EstimatorConfig()))
        finally:
            ctrl.close()
        err = np.abs(dp_model.wrap_angle(plant.x - np.array([math.pi, 0.0, 0.0, 0.0])))
        upright[compensate] = bool(np.all(err < np.array([0.1, 0.1, 0.5, 0.5])))
        assert np.all(log.u[:, 1] == 0.0)
        if compensate:
            ident = ctrl.identification
            assert ident["measurement_delay_samples"] == 8
            assert ident["measurement_delay_compensated_s"] == pytest.approx(8 * PERIOD)
    assert upright == {True: True, False: False}


@pytest.mark.closed_loop
def test_a_two_sample_delay_is_identified_but_not_predicted() -> None:
    """Below ``min_delay_samples`` (3) the delay is reported and the state passed on as measured:
    1-2 samples the loop tolerates, and predicting them cost the organizer benchmark's cell 204
    (1 measurement + 1 extra command sample) 4-12 points of its first minute (decision 0026)."""
    from dp_bringup.closed_loop import run_closed_loop
    from dp_estimator import EstimatorConfig, VelocityEstimator
    from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
    from dp_nmpc.factory import build_controller

    nominal = dp_model.load_shipped()
    plant = SimPlant(SimPlantConfig.from_yaml(robot="pendubot", seed=1, measurement_latency_steps=2),
                     nominal)
    ctrl = build_controller("pendubot", "compliant", nominal)
    try:
        run_closed_loop(plant, ctrl, 3.0, VelocityEstimator(EstimatorConfig()))
    finally:
        ctrl.close()
    ident = ctrl.identification
    assert ident is not None and ident["measurement_delay_samples"] == 2
    assert "measurement_delay_compensated_s" not in ident and ctrl._predictor is None
    # without sample-time jitter a measurement delay and a command delay look the same to the
    # fit: none of it is re-stamped (decision 0028)
    assert ident["restamp_samples"] == 0


@pytest.mark.closed_loop
@pytest.mark.parametrize("robot", ["pendubot", "acrobot"])
def test_the_estimator_is_told_a_delay_under_jitter_and_the_swing_up_holds(robot: str) -> None:
    """Values 2 samples old under the real control run's step sequence (from step 5000: long
    steps during the swing-up): the startup hands the delay to the estimator, which then times
    each sample's values at their own stamp; the run ends upright. Told nothing, both robots
    ended hanging here (decision 0028)."""
    from dp_bringup.closed_loop import run_closed_loop
    from dp_estimator import EstimatorConfig, VelocityEstimator
    from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
    from dp_nmpc.factory import build_controller

    nominal = dp_model.load_shipped()
    plant = SimPlant(SimPlantConfig.from_yaml(robot=robot, seed=1, measurement_latency_steps=2,
                                              jitter_replay="cell202", jitter_replay_start=5000),
                     nominal)
    est = VelocityEstimator(EstimatorConfig())
    ctrl = build_controller(robot, "compliant", nominal)
    try:
        log = run_closed_loop(plant, ctrl, 10.0, est)
    finally:
        ctrl.close()
    assert ctrl.identification["restamp_samples"] == 2 and est.measurement_delay_samples == 2
    assert ctrl.identification["stalls_predicted_samples"] == 2        # decision 0055
    hedged = ctrl.record().stall_hedged_updates                          # decision 0056: the pendubot's
    assert (hedged > 0) == (robot == "pendubot"), hedged
    e1, e2 = log.final_error()
    assert log.exception is None and e1 < 0.05 and e2 < 0.05, (e1, e2)


@pytest.mark.unit
@pytest.mark.parametrize("lag_s", [0.005, 0.02, 0.025])
def test_lag_compensator_replaces_the_lag_by_a_faster_one(lag_s: float) -> None:
    """Against the lag driven by what it sent (``lag_response``, independent of the
    compensator): a held torque is approached with the pole (a - b) / (1 - b) per period, and a
    single command from y would reach w in exactly the horizon."""
    from dp_nmpc.delay import LagCompensator

    comp = LagCompensator(lag_s, PERIOD, 0.01, 0.13)
    w = np.array([0.0, 0.04])
    sent, applied = [], []
    for _ in range(40):
        u = comp.command(w)
        sent.append(u[1])
        assert u[0] == 0.0                     # no torque where none is planned
        applied.append(comp.sent(u)[1])
    np.testing.assert_allclose(applied, lag_response(np.array(sent), lag_s, PERIOD), rtol=0, atol=1e-15)
    a, b = math.exp(-PERIOD / lag_s), math.exp(-0.01 / lag_s)
    pole = (a - b) / (1 - b)
    y_end = np.array([w[1] * (1 - pole ** (k + 1)) for k in range(40)])
    y = 0.0
    for k, u in enumerate(sent):               # the lag's end-of-period output, step by step
        y = u + (y - u) * a
        assert y == pytest.approx(y_end[k], abs=1e-15)
    # the first command, held from y = 0 over the 4 periods of the horizon, would reach w
    assert sent[0] * (1 - a ** 4) == pytest.approx(w[1])
    assert max(sent) < 0.13                    # unclipped throughout


@pytest.mark.unit
def test_lag_compensator_clips_keeps_zeros_and_rejects_bad_settings() -> None:
    from dp_nmpc.delay import LagCompensator

    comp = LagCompensator(0.025, PERIOD, 0.01, 0.13)
    u = comp.command(np.array([0.0, 0.1]))           # 3 x 0.1 wanted
    assert u[0] == 0.0 and u[1] == 0.13
    comp.sent(u)
    assert comp.y[1] == pytest.approx(0.13 * (1 - math.exp(-0.1)))   # the clipped command acted
    assert comp.command(np.zeros(2)).tolist() == [0.0, 0.0]      # a stop stays a stop
    for bad in ((0.0, PERIOD, 0.01, 0.13), (0.02, PERIOD, 0.0, 0.13), (0.02, PERIOD, 0.01, -1.0)):
        with pytest.raises(ValueError, match="LagCompensator"):
            LagCompensator(*bad)


@pytest.mark.closed_loop
def test_acrobot_holds_under_a_20ms_torque_lag_it_identifies() -> None:
    """A motor whose torque follows the command with a 20-ms time constant: the startup
    identifies the lag from the excitation and the compensator keeps the hold (the full grid's
    torque-response family: 15/21 without, 21/21 with; decision 0033). Since decision 0064's
    estimator this plant holds without the compensator too (also at 25 ms)."""
    from dp_bringup.closed_loop import run_closed_loop
    from dp_bringup.robustness import BOX, _box_error
    from dp_estimator import EstimatorConfig, VelocityEstimator
    from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
    from dp_nmpc.factory import build_controller

    nominal = dp_model.load_shipped()
    upright = {}
    for horizon in (0.01, 0.0):
        plant = SimPlant(SimPlantConfig.from_yaml(robot="acrobot", seed=0, torque_time_constant_s=0.02),
                         nominal)
        ctrl = build_controller("acrobot", "compliant", nominal, startup={"lag_horizon_s": horizon})
        try:
            log = run_closed_loop(plant, ctrl, 10.0, VelocityEstimator(EstimatorConfig()))
        finally:
            ctrl.close()
        upright[horizon] = bool(np.all(_box_error(plant.x)[0] < np.array(BOX)))
        assert np.all(log.u[:, 0] == 0.0) and np.abs(log.u[:, 1]).max() <= 0.13
        assert ctrl.identification["torque_lag_s"] == pytest.approx(0.02)
        assert ("torque_lag_compensated_s" in ctrl.identification) == (horizon > 0)
    assert upright == {0.01: True, 0.0: True}


def _rms_by_loop(u, e, k, lags_s):
    """The per-shift loop estimate_transport ran before decision 0060: the reference it must
    equal bit for bit (the lock-step tables rest on the startup's exact arithmetic)."""
    rms = np.empty((NOMINAL_SHIFT + 11, len(lags_s)))
    for j, lag in enumerate(lags_s):
        y = lag_response(u, float(lag), PERIOD)
        for s in range(rms.shape[0]):
            rms[s, j] = float(np.sqrt(np.mean((e[k] - y[k - s]) ** 2)))
    return rms


@pytest.mark.unit
@pytest.mark.parametrize("seed", range(6))
def test_kept_lag_responses_and_the_shift_matrix_give_the_loops_numbers_bit_for_bit(seed):
    """LagResponses, fed one command at a time, equals lag_response for every lag; the
    estimate from them, and from the vectorised shifts, equals the per-shift loop's exactly,
    with missing efforts and a long step in the record."""
    from dp_nmpc import delay

    rng = np.random.default_rng(seed)
    n = int(rng.integers(200, 900))
    u = _excitation(n) + 0.01 * rng.standard_normal(n)
    e = _effort(u, int(rng.integers(0, 4)), float(rng.choice(delay.LAG_GRID_S)), 1e-3, seed)
    e[rng.random(n) < 0.03] = np.nan
    t_s = np.arange(n) * PERIOD
    t_s[n // 2:] += 0.02                              # a stall halfway
    kept = delay.LagResponses(delay.LAG_GRID_S, PERIOD)
    for v in u:
        kept.append(float(v))
    R = kept.array()
    for j, lag in enumerate(delay.LAG_GRID_S):
        np.testing.assert_array_equal(R[j], lag_response(u, lag, PERIOD))
    got = estimate_transport(u, e, PERIOD, 10, t_s=t_s)
    assert estimate_transport(u, e, PERIOD, 10, t_s=t_s, responses=R) == got
    # the residuals the estimate reports are the loop's, to the last bit
    k = np.arange(NOMINAL_SHIFT + 10, n)
    k = k[np.isfinite(e[k])]
    steps = np.diff(t_s)
    long = np.concatenate([[0], np.cumsum(steps > delay.REGULAR_STEP * float(np.median(steps)))])
    regular = k[long[k] == long[k - NOMINAL_SHIFT - 10]]
    k = regular if regular.size >= 50 else k
    loop = _rms_by_loop(u, e, k, delay.LAG_GRID_S)
    assert got.rms_nm == loop[got.shift_samples].min()
    assert got.rms_nominal_nm == loop[NOMINAL_SHIFT].min()
    with pytest.raises(ValueError, match="responses"):
        estimate_transport(u, e, PERIOD, 10, t_s=t_s, responses=R[:, :-1])
