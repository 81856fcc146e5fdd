"""The hardware velocity's noise, measured online (dp_estimator.noise; decision 0023)."""

from __future__ import annotations

import numpy as np
import pytest

from dp_estimator import EstimatorConfig, VelocityEstimator
from dp_estimator.noise import NoiseMonitor, noise_scale


def _slow_record(n: int = 2000, sigma: tuple[float, float] = (0.3, 0.3), seed: int = 0):
    """Slow swaying (|dq| <= 0.3 rad/s) on jittered 2-3 ms steps, white noise on the velocity:
    t (n,), q (n, 2), dq_true (n, 2), dq_hw (n, 2)."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.002, 0.003, n))
    q = np.c_[0.1 * np.sin(3.0 * t), 0.05 * np.sin(5.0 * t)]
    dq = np.c_[0.3 * np.cos(3.0 * t), 0.25 * np.cos(5.0 * t)]
    return t, q, dq, dq + rng.normal(0.0, 1.0, (n, 2)) * np.asarray(sigma)


@pytest.mark.unit
@pytest.mark.parametrize("sigma", [(0.05, 0.3), (0.5, 0.02)])
def test_monitor_measures_white_noise_on_uneven_steps(sigma):
    t, q, _, dq_hw = _slow_record(sigma=sigma)
    m = NoiseMonitor(window=800)
    m.restart(q[0], dq_hw[0])
    for k in range(1, t.size):
        m.add(t[k] - t[k - 1], q[k], dq_hw[k])
    np.testing.assert_allclose(m.sigma, sigma, rtol=0.12)


@pytest.mark.unit
def test_monitor_median_equals_numpys_over_the_running_window():
    """The monitor keeps its window sorted instead of calling np.median in the loop: the same
    sigma as np.median over the last ``window`` values, at every update, while the window
    fills and after it starts dropping values."""
    t, q, _, dq_hw = _slow_record(n=3000, sigma=(0.1, 0.2), seed=5)
    m = NoiseMonitor(window=301, every=7, min_steps=10)
    m.restart(q[0], dq_hw[0])
    updates = 0
    for k in range(1, t.size):
        if m.add(t[k] - t[k - 1], q[k], dq_hw[k]):
            for j in range(2):
                if len(m._d2[j]) >= 10:
                    assert m.sigma[j] == 1.4826 * float(np.median(m._d2[j])), (k, j)
                    updates += 1
    assert updates > 500 and len(m._d2[0]) == 301


@pytest.mark.unit
def test_monitor_ignores_fast_motion_and_waits_for_enough_samples():
    """A noise-free swing at up to 20 rad/s (jerks of 1e4 rad/s^3) is not noise: its steps are
    not counted, so nothing is measured; slow noise-free motion measures ~0."""
    t = np.arange(1, 1000) * 0.0025
    q = np.c_[2.0 * np.sin(10.0 * t), np.sin(20.0 * t)]
    dq = np.c_[20.0 * np.cos(10.0 * t), 20.0 * np.cos(20.0 * t)]
    m = NoiseMonitor(window=800)
    m.restart(q[0], dq[0])
    updated = [m.add(0.0025, q[k], dq[k]) for k in range(1, t.size)]
    assert any(updated) and np.all(np.isnan(m.sigma)), m.sigma
    t2, q2, dq2, _ = _slow_record(sigma=(0.0, 0.0))
    m.restart(q2[0], dq2[0])
    for k in range(1, t2.size):
        m.add(t2[k] - t2[k - 1], q2[k], dq2[k])
    assert np.all(m.sigma < 1e-4), m.sigma


@pytest.mark.unit
def test_noise_scale():
    np.testing.assert_allclose(noise_scale(np.array([0.5, 0.1]), (0.05, 0.34)), [10.0, 1.0])
    np.testing.assert_allclose(noise_scale(np.array([np.nan, 0.1]), (0.05, 0.34)), [1.0, 1.0])


@pytest.mark.unit
def test_estimator_widens_the_hardware_velocity_sd_and_filters_more():
    """Shoulder noise 10x the reference: its SD is widened ~10x and the estimate's error drops
    below the one with the widening off; the elbow (noise below its reference) is left as is.
    (The kinematic filter: the record's sway is not the model's motion.)"""
    t, q, dq, dq_hw = _slow_record(n=3000, sigma=(0.5, 0.1))
    errs = {}
    for adapt in (True, False):
        est = VelocityEstimator(EstimatorConfig(method="kinematic", adapt_dq_hw_noise=adapt))
        out = np.array([est.update(t[k], q[k], dq_hw[k], [0.0, 0.0])[1] for k in range(t.size)])
        errs[adapt] = np.sqrt(np.mean((out[1000:] - dq[1000:]) ** 2, axis=0))
        if adapt:
            np.testing.assert_allclose(est.dq_hw_noise_rad_s, [0.5, 0.1], rtol=0.12)
            assert 8.0 < est.noise_scale[0] < 12.0 and est.noise_scale[1] == 1.0, est.noise_scale
        else:
            np.testing.assert_array_equal(est.noise_scale, [1.0, 1.0])
    assert errs[True][0] < 0.7 * errs[False][0], errs


@pytest.mark.unit
def test_tuning_replay_widens_as_the_estimator_does():
    """The tuning's batched kinematic filter applies the same widening: same output exactly."""
    from dp_estimator.tuning import TUNING_GRID, grid_velocities

    t, q, _, dq_hw = _slow_record(n=1500, sigma=(0.4, 0.6))
    base = EstimatorConfig(method="kinematic")
    v = grid_velocities(t, q, dq_hw, [TUNING_GRID[0]], base)
    from dp_estimator.tuning import candidate_config

    est = VelocityEstimator(candidate_config(TUNING_GRID[0], base))
    out = np.array([est.update(t[k], q[k], dq_hw[k])[1] for k in range(t.size)])
    assert np.all(est.noise_scale > 1.5), est.noise_scale
    np.testing.assert_allclose(out, v[0], rtol=0, atol=1e-9)


@pytest.mark.closed_loop
def test_acrobot_holds_with_the_real_cells_elbow_noise():
    """The whole product (startup identification, recovery, fused estimator) on a nominal cell
    whose elbow hardware velocity is as noisy as cell 202's (0.3 rad/s, 6x the shoulder's):
    upright at 10 s, the passive torque exactly 0 (with the Kalman part's former acceleration
    noise, (10, 30) rad/s^2, it was down again at 10 s on seeds 0, 1 and 2)."""
    import dp_model
    from dp_bringup import robustness as R
    from dp_bringup.closed_loop import run_closed_loop
    from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig

    params = dp_model.load_shipped()
    plant = SimPlant(SimPlantConfig.from_yaml(robot="acrobot", seed=0, elbow_noise_factor=6.0),
                     params)
    ctrl = R.build_controller(R.TrialSpec(0, "acrobot", "test", {}, 0), params)
    est = VelocityEstimator(EstimatorConfig())
    try:
        log = run_closed_loop(plant, ctrl, 10.0, est)
    finally:
        ctrl.close()
    assert log.exception is None
    assert np.all(log.u[:, 0] == 0.0)
    assert np.all(R._box_error(plant.x)[0] < np.array(R.BOX)), plant.x
    np.testing.assert_allclose(est.dq_hw_noise_rad_s, [0.05, 0.3], rtol=0.35)
