"""SimPlant perturbation models (robustness families): each does what it claims, checked against
an independent computation of the same quantity."""

from __future__ import annotations

import numpy as np
import pytest

import dp_model
from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig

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
