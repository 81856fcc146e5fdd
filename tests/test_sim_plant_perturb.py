"""SimPlant perturbation models (robustness families): each does what it claims, checked against
an independent computation of the same quantity."""

from __future__ import annotations

import numpy as np
import pytest

import dp_model
from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig, load_step_sequence

pytestmark = pytest.mark.unit

P = dp_model.load_shipped()
H = 0.0025


def swing_commands(n: int, robot: str = "acrobot") -> np.ndarray:
    """A smooth, sign-changing torque on the active joint (n, 2) N m: the velocities vary."""
    j = 1 if robot == "acrobot" else 0
    taus = np.zeros((n, 2))
    taus[:, j] = 0.08 * np.sin(2 * np.pi * 1.3 * H * np.arange(n))
    return taus


def run(plant: SimPlant, taus: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample times (n+1,), true states (n+1, 4) and measured velocities (n+1, 2)."""
    ts, xs, dqs = [plant.t], [plant.x.copy()], [plant.measure().dq]
    for tau in taus:
        s = plant.step(tau)
        ts.append(plant.t)
        xs.append(plant.x.copy())
        dqs.append(s.dq)
    return np.array(ts), np.array(xs), np.array(dqs)


def interp_true_velocity(ts: np.ndarray, dq_true: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """np.interp of each true velocity at t_query, clamped to the first sample before t_0."""
    return np.stack([np.interp(t_query, ts, dq_true[:, j]) for j in range(2)], axis=1)


@pytest.mark.parametrize("lag_s", [0.0, 0.001, 0.0025, 0.003, 0.006, 0.025, 0.0071])
def test_velocity_lag_is_true_velocity_interpolated_at_t_minus_lag(lag_s: float):
    plant = SimPlant(SimPlantConfig.ideal(velocity_lag_s=lag_s), P)
    ts, xs, dqs = run(plant, swing_commands(400))
    want = interp_true_velocity(ts, xs[:, 2:4], ts - lag_s)
    np.testing.assert_allclose(dqs, want, rtol=0, atol=1e-12)
    if lag_s > H:   # beyond one period the lag is no longer capped at one period
        cap = interp_true_velocity(ts, xs[:, 2:4], ts - H)
        assert np.max(np.abs(dqs - cap)) > 1e-3


def test_velocity_lag_with_period_jitter_uses_actual_sample_times():
    plant = SimPlant(SimPlantConfig.ideal(velocity_lag_s=0.006, jitter_s=0.0005, seed=3), P)
    ts, xs, dqs = run(plant, swing_commands(400))
    assert np.std(np.diff(ts)) > 1e-4
    np.testing.assert_allclose(dqs, interp_true_velocity(ts, xs[:, 2:4], ts - 0.006), rtol=0, atol=1e-12)


def test_velocity_lag_within_one_period_is_the_previous_two_point_formula():
    """Up to one period the model is unchanged: (1 - w) dq_k + w dq_(k-1), w = lag / period."""
    lag_s = 0.002
    plant = SimPlant(SimPlantConfig.ideal(velocity_lag_s=lag_s), P)
    ts, xs, dqs = run(plant, swing_commands(200))
    w = lag_s / H
    want = (1 - w) * xs[1:, 2:4] + w * xs[:-1, 2:4]
    np.testing.assert_array_equal(dqs[0], xs[0, 2:4])
    np.testing.assert_allclose(dqs[1:], want, rtol=0, atol=1e-13)


def step_commands(n: int, robot: str, value: float) -> np.ndarray:
    taus = np.zeros((n, 2))
    taus[:, 1 if robot == "acrobot" else 0] = value
    return taus


@pytest.mark.parametrize("robot", ["acrobot", "pendubot"])
@pytest.mark.parametrize("tc_s", [0.001, 0.01, 0.025])
def test_torque_lag_is_the_exact_first_order_step_response(robot: str, tc_s: float):
    """Step u: the torque over period k is the mean of u (1 - exp(-t/T)) over [k h, (k+1) h]."""
    u, n = 0.02, 40
    plant = SimPlant(SimPlantConfig.ideal(robot=robot, torque_time_constant_s=tc_s), P)
    j = 1 if robot == "acrobot" else 0
    applied, efforts = [], []
    for tau in step_commands(n, robot, u):
        efforts.append(plant.step(tau).effort[j])
        applied.append(plant.tau_applied.copy())
    applied = np.array(applied)
    k = np.arange(n)
    want = u * (1 - tc_s / H * (np.exp(-k * H / tc_s) - np.exp(-(k + 1) * H / tc_s)))
    np.testing.assert_allclose(applied[:, j], want, rtol=0, atol=1e-14)
    np.testing.assert_array_equal(applied[:, 1 - j], 0.0)
    np.testing.assert_array_equal(efforts, applied[:, j])      # the measured effort is the applied one
    assert plant.exception is None
    # the rollout under that torque sequence is the dp_model one
    free = SimPlant(SimPlantConfig.ideal(robot=robot), P)
    for tau in applied:
        free.step(tau)
    np.testing.assert_allclose(plant.x, free.x, rtol=0, atol=1e-12)


def test_torque_lag_off_applies_the_command():
    plant = SimPlant(SimPlantConfig.ideal(), P)
    taus = swing_commands(50)
    for tau in taus:
        plant.step(tau)
        np.testing.assert_array_equal(plant.tau_applied, tau)


@pytest.mark.parametrize("robot", ["acrobot", "pendubot"])
def test_torque_noise_on_the_active_joint_only_seeded(robot: str):
    sigma, n = 0.01, 4000
    j = 1 if robot == "acrobot" else 0
    taus = step_commands(n, robot, 0.0)

    def noise(seed: int) -> np.ndarray:
        plant = SimPlant(SimPlantConfig.ideal(robot=robot, torque_noise_nm=sigma, seed=seed), P)
        out = []
        for tau in taus:
            plant.step(tau)
            out.append(plant.tau_applied.copy())
        return np.array(out)

    a = noise(1)
    np.testing.assert_array_equal(a[:, 1 - j], 0.0)
    assert abs(np.std(a[:, j]) - sigma) < 0.05 * sigma      # 4000 draws: relative SE ~1.1 %
    assert abs(np.mean(a[:, j])) < 4 * sigma / np.sqrt(n)
    assert abs(np.corrcoef(a[1:, j], a[:-1, j])[0, 1]) < 0.06  # white
    np.testing.assert_array_equal(a, noise(1))
    assert not np.array_equal(a, noise(2))


def test_torque_noise_has_a_constant_spectral_density_under_jitter():
    """On a jittered step of h the draw's SD is sigma sqrt(period / h): the impulse over the step
    has variance sigma**2 period h, as white noise of the nominal period's density gives; a
    stall is not one draw held for 20 periods (decision 0030)."""
    sigma, n = 0.01, 6000
    cfg = SimPlantConfig.ideal(robot="pendubot", torque_noise_nm=sigma, seed=3, jitter_replay="cell202",
                               jitter_replay_scale=2.0)
    plant = SimPlant(cfg, P)
    noise, h = [], []
    for _ in range(n):
        t0 = plant.t
        plant.step(np.zeros(2))
        noise.append(plant.tau_applied[0])
        h.append(plant.t - t0)
    noise, h = np.array(noise), np.array(h)
    z = noise * np.sqrt(h / cfg.period_s)            # N(0, sigma**2) if the density is constant
    assert abs(np.std(z) - sigma) < 0.05 * sigma
    long = h > 8 * cfg.period_s
    assert long.sum() >= 30                          # the replay's stalls, doubled
    # impulse SD on the stalls: sigma sqrt(period h), far below a held draw's sigma h
    imp = np.abs(noise[long] * h[long])
    assert np.sqrt(np.mean(imp**2)) < 1.3 * sigma * np.sqrt(cfg.period_s * np.mean(h[long]))
    assert np.sqrt(np.mean(imp**2)) < 0.4 * sigma * np.mean(h[long])


def test_new_noise_streams_leave_the_velocity_noise_unchanged():
    taus = swing_commands(100)
    base = dict(velocity_noise_rad_s=0.05, seed=4)
    _, _, dq0 = run(SimPlant(SimPlantConfig.ideal(**base), P), taus)
    plant = SimPlant(SimPlantConfig.ideal(**base, torque_noise_nm=0.0), P)
    _, _, dq1 = run(plant, taus)
    np.testing.assert_array_equal(dq0, dq1)


def test_shipped_step_sequence_is_the_real_control_run():
    steps = load_step_sequence("cell202")
    assert steps.shape == (6311,)
    assert abs(steps.mean() - 0.002852) < 1e-6
    assert abs(steps.max() - 0.0495790) < 1e-6
    assert abs(np.median(steps) - 0.0025003) < 1e-6


@pytest.mark.parametrize("scale", [0.0, 0.5, 1.0, 2.0])
def test_jitter_replay_reproduces_the_shipped_steps_scaled(scale: float):
    steps = load_step_sequence("cell202")
    start, n = 6300, 40          # crosses the end: the sequence cycles
    plant = SimPlant(SimPlantConfig.ideal(jitter_replay="cell202", jitter_replay_scale=scale,
                                          jitter_replay_start=start), P)
    ts, _, _ = run(plant, np.zeros((n, 2)))
    idx = (start + np.arange(n)) % len(steps)
    want = H + scale * (steps[idx] - 0.0025)
    np.testing.assert_allclose(np.diff(ts), want, rtol=0, atol=1e-12)
    if scale == 1.0:
        np.testing.assert_allclose(np.diff(ts), steps[idx], rtol=0, atol=1e-12)
    if scale == 0.0:
        np.testing.assert_array_equal(ts, H * np.arange(n + 1))


def test_jitter_replay_integrates_over_the_actual_step():
    plant = SimPlant(SimPlantConfig.ideal(jitter_replay="cell202", jitter_replay_start=0), P)
    x0 = np.array([0.3, -0.2, 0.0, 0.0])
    plant.reset(x0)
    ts, xs, _ = run(plant, np.zeros((30, 2)))
    f = dp_model.multi_step_function(5)
    x = x0
    for h, x_plant in zip(np.diff(ts), xs[1:], strict=True):
        x = np.asarray(f(x, np.zeros(2), h / 5, P.to_vector())).reshape(4)
        np.testing.assert_allclose(x_plant, x, rtol=0, atol=1e-12)


def test_jitter_replay_from_a_text_file(tmp_path):
    path = tmp_path / "steps.txt"
    path.write_text("0.0025\n0.0030\n0.0100\n")
    plant = SimPlant(SimPlantConfig.ideal(jitter_replay=str(path)), P)
    ts, _, _ = run(plant, np.zeros((6, 2)))
    np.testing.assert_allclose(np.diff(ts), [0.0025, 0.003, 0.01] * 2, rtol=0, atol=1e-15)


def test_bad_perturbation_settings_are_rejected(tmp_path):
    with pytest.raises(ValueError, match="jitter_replay 'nope'"):
        SimPlantConfig(jitter_replay="nope")
    bad = tmp_path / "bad.txt"
    bad.write_text("0.0025\n-1\n")
    with pytest.raises(ValueError, match="bad.txt"):
        SimPlantConfig(jitter_replay=str(bad))
    for name in ("torque_noise_nm", "torque_time_constant_s", "jitter_replay_scale"):
        with pytest.raises(ValueError, match=name):
            SimPlantConfig(**{name: -0.1})


def test_ten_ms_measurement_latency_shifts_by_exactly_four_samples():
    taus = swing_commands(200)
    cfg = dict(velocity_lag_s=0.003, velocity_noise_rad_s=0.05, quantisation_rad=2 * np.pi / 65536)
    now = SimPlant(SimPlantConfig.ideal(**cfg), P)
    late = SimPlant(SimPlantConfig.ideal(**cfg, measurement_latency_steps=4), P)
    a = [now.measure()] + [now.step(t) for t in taus]
    b = [late.measure()] + [late.step(t) for t in taus]
    assert [s.t for s in a] == [s.t for s in b]                 # stamps are not delayed
    for k in range(4, len(a)):
        np.testing.assert_array_equal(b[k].q, a[k - 4].q)
        np.testing.assert_array_equal(b[k].dq, a[k - 4].dq)


def run_q(plant: SimPlant, taus: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sample times (n+1,), true states (n+1, 4), measured positions and velocities (n+1, 2)."""
    ts, xs, qs, dqs = [plant.t], [plant.x.copy()], [plant.measure().q], [plant.measure().dq]
    for tau in taus:
        s = plant.step(tau)
        ts.append(plant.t)
        xs.append(plant.x.copy())
        qs.append(s.q)
        dqs.append(s.dq)
    return np.array(ts), np.array(xs), np.array(qs), np.array(dqs)


@pytest.mark.parametrize("age_s", [0.0025, 0.001])
def test_reading_age_shows_the_state_a_uniform_age_before_the_stamp(age_s: float):
    """Positions and hardware velocity of a sample show the true state at one earlier time,
    t - a (velocity: t - lag - a), with a ~ U(0, A); the stamp stays the sample time."""
    lag = 0.003
    plant = SimPlant(SimPlantConfig.ideal(reading_age_max_s=age_s, velocity_lag_s=lag, seed=5), P)
    ts, xs, qs, dqs = run_q(plant, swing_commands(2000))
    np.testing.assert_allclose(ts, H * np.arange(len(ts)), rtol=0, atol=1e-12)
    j = 1                                     # the driven elbow moves fastest
    fast = np.abs(xs[:, 2 + j]) > 2.0
    fast[:2] = False
    dev, v = xs[fast, j] - qs[fast, j], xs[fast, 2 + j]
    acc = np.gradient(xs[:, 2 + j], ts)[fast]
    a = dev / v
    for _ in range(3):                        # q(t) - q(t - a) = v a - acc a^2 / 2
        a = (dev + 0.5 * acc * a**2) / v
    assert fast.sum() > 300
    assert a.min() > -0.02 * age_s and a.max() < 1.02 * age_s
    assert abs(a.mean() - age_s / 2) < 0.06 * age_s
    assert abs(a.std() - age_s / np.sqrt(12)) < 0.1 * age_s / np.sqrt(12)
    # the velocity of the same sample is the true one at t - lag - a
    want = interp_true_velocity(ts, xs[:, 2:4], ts[fast] - lag - a)
    assert np.max(np.abs(dqs[fast, j] - want[:, j])) < 2e-3 * np.max(np.abs(xs[:, 2 + j]))


def test_reading_age_off_is_the_sample_itself_and_leaves_other_streams():
    taus = swing_commands(200)
    base = dict(velocity_noise_rad_s=0.05, torque_noise_nm=0.004, seed=4)
    _, xs, qs, dq0 = run_q(SimPlant(SimPlantConfig.ideal(**base), P), taus)
    np.testing.assert_array_equal(qs, xs[:, :2])
    _, _, _, dq1 = run_q(SimPlant(SimPlantConfig.ideal(**base, reading_age_max_s=0.0), P), taus)
    np.testing.assert_array_equal(dq0, dq1)
