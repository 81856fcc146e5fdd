"""The hardware-velocity lag regression (dp_estimator.lag_regression, decision 0054) against lags
put into synthetic records, with sample-time jitter and a reading age shared by both joints."""

from __future__ import annotations

import numpy as np
import pytest

from dp_estimator import EstimatorConfig, VelocityEstimator
from dp_estimator.lag_regression import LagRegression

pytestmark = pytest.mark.unit


def _record(lag_s: float, seconds: float = 6.0, seed: int = 0, age_max_s: float = 0.0025,
            noise_rad_s: float = 0.1):
    """Stamps (2.5 ms +- jitter, a few long steps), positions and a hardware velocity that is the
    true one ``lag_s`` late, both read ``age`` ~ U(0, age_max_s) before the stamp, plus noise."""
    rng = np.random.default_rng(seed)
    steps = 0.0025 + rng.normal(0.0, 0.0003, int(seconds / 0.0025))
    steps[rng.integers(0, steps.size, 20)] = 0.012
    t = np.cumsum(np.clip(steps, 0.001, None))
    w = np.array([[6.0, 15.0, 26.0], [8.0, 18.0, 34.0]])     # rad/s per joint: up to ~200 rad/s^2
    amp = np.array([[0.8, 0.3, 0.08], [1.2, 0.4, 0.1]])      # rad

    def q_at(s):
        return np.stack([(amp[j] * np.sin(np.outer(s, w[j]))).sum(axis=1) for j in range(2)], 1)

    def v_at(s):
        return np.stack([(amp[j] * w[j] * np.cos(np.outer(s, w[j]))).sum(axis=1) for j in range(2)], 1)

    age = rng.uniform(0.0, age_max_s, t.size)
    q = q_at(t - age)
    dq = v_at(t - age - lag_s) + rng.normal(0.0, noise_rad_s, (t.size, 2))
    return t, q, dq


def _run(reg: LagRegression, t, q, dq) -> np.ndarray:
    out = np.empty(t.size)
    out[0] = reg.update(0.0, q[0], dq[0])
    for k in range(1, t.size):
        out[k] = reg.update(t[k] - t[k - 1], q[k], dq[k])
    return out


@pytest.mark.parametrize("lag_s", [0.0, 0.003, 0.006])
def test_recovers_the_lag_through_jitter_and_a_shared_reading_age(lag_s):
    t, q, dq = _record(lag_s)
    est = _run(LagRegression(prior_s=0.0015, max_lag_s=0.01), t, q, dq)
    late = est[t > 3.0]
    assert np.all(np.abs(late - lag_s) < 0.0003), (lag_s, late.min(), late.max())


def test_without_motion_the_prior_stays():
    t = np.arange(1, 2000) * 0.0025
    q = np.full((t.size, 2), 0.3)
    dq = np.random.default_rng(1).normal(0.0, 0.05, (t.size, 2))
    est = _run(LagRegression(prior_s=0.002, max_lag_s=0.01), t, q, dq)
    assert np.all(est == 0.002)


def test_estimate_is_kept_in_range_and_bad_settings_are_refused():
    t, q, dq = _record(0.0)
    est = _run(LagRegression(prior_s=0.0, max_lag_s=0.01), t, q, -dq)   # a sign error: nonsense
    assert np.all((est >= 0.0) & (est <= 0.01))
    for kw in ({"tau_s": 0.0}, {"memory_s": -1.0}, {"prior_s": 0.02}, {"min_acc_rad_s2": 0.0}):
        args = {"prior_s": 0.001, "max_lag_s": 0.01, **kw}
        with pytest.raises(ValueError, match="LagRegression"):
            LagRegression(**args)


@pytest.mark.parametrize("lag_s", [0.0, 0.005])
def test_the_estimator_uses_the_regression_in_both_filters(lag_s):
    """With ``lag_source="regression"`` the estimator reports the regression's lag, and its
    kinematic filter runs with it (no lag state of its own)."""
    t, q, dq = _record(lag_s, seed=2)
    est = VelocityEstimator(EstimatorConfig(lag_source="regression"))
    ref = LagRegression(prior_s=EstimatorConfig().kin_hw_lag_s, max_lag_s=EstimatorConfig().max_lag_s)
    est.update(float(t[0]), q[0], dq[0], np.zeros(2))     # initialises; the regression starts next
    for k in range(1, t.size):
        est.update(float(t[k]), q[k], dq[k], np.zeros(2))
        want = ref.update(t[k] - t[k - 1], q[k], dq[k])
    assert est.lag_s == pytest.approx(want, abs=1e-12)
    assert abs(est.lag_s - lag_s) < 0.0003
    assert est._bank.x[0, 0, 3] == est._bank.x[0, 1, 3] == pytest.approx(want, abs=1e-12)
    assert np.all(est._bank.P[0, [3, 7], :] == 0.0)
