"""The evaluation's paired p95 ratio and its block-bootstrap interval (dp_estimator.evaluation)."""

from __future__ import annotations

import numpy as np
import pytest

from dp_estimator.evaluation import p95_ratio_interval, velocity_p95

pytestmark = pytest.mark.unit


def _signals(n: int = 4000, seed: int = 1):
    rng = np.random.default_rng(seed)
    t = np.cumsum(np.full(n, 0.0025))
    ref = np.column_stack([15.0 * np.sin(2 * np.pi * 1.3 * t), 4.0 * np.cos(2 * np.pi * 0.7 * t)])
    return t, ref, rng


def test_ratio_is_the_quotient_of_velocity_p95_and_exact_for_a_scaled_error():
    t, ref, rng = _signals()
    err = rng.normal(0.0, 0.3, ref.shape)
    a, b = ref + 0.5 * err, ref + err
    for fast in (None, 10.0):
        ratio, lo, hi = p95_ratio_interval(a, b, ref, t, fast_rad_s=fast, n_boot=200)
        assert ratio == pytest.approx(velocity_p95(a, ref, fast_rad_s=fast)
                                      / velocity_p95(b, ref, fast_rad_s=fast), rel=1e-12)
        # an error exactly half the other's gives 0.5 in every resample
        assert ratio == pytest.approx(0.5) and lo == pytest.approx(0.5) and hi == pytest.approx(0.5)


def test_interval_covers_one_for_equal_estimators_and_excludes_it_for_a_clear_winner():
    t, ref, rng = _signals()
    a = ref + rng.normal(0.0, 0.3, ref.shape)
    b = ref + rng.normal(0.0, 0.3, ref.shape)        # the same error law: a tie
    ratio, lo, hi = p95_ratio_interval(a, b, ref, t, n_boot=300)
    assert lo < 1.0 < hi and lo < ratio < hi
    c = ref + rng.normal(0.0, 0.2, ref.shape)        # a third smaller: a clear win
    ratio, lo, hi = p95_ratio_interval(c, b, ref, t, n_boot=300)
    assert hi < 1.0 and ratio == pytest.approx(2.0 / 3.0, rel=0.1)
    # fewer samples (only the fast ones) give a wider interval
    _, lo_f, hi_f = p95_ratio_interval(a, b, ref, t, fast_rad_s=14.0, n_boot=300)
    assert hi_f - lo_f > hi - lo


def test_same_seed_same_interval_and_no_fast_motion_gives_nan():
    t, ref, rng = _signals()
    a, b = ref + rng.normal(0, 0.3, ref.shape), ref + rng.normal(0, 0.3, ref.shape)
    assert p95_ratio_interval(a, b, ref, t, seed=4) == p95_ratio_interval(a, b, ref, t, seed=4)
    assert all(np.isnan(p95_ratio_interval(a, b, ref, t, fast_rad_s=100.0)))


def test_bad_shapes_and_settings_are_refused():
    t, ref, _ = _signals(100)
    with pytest.raises(ValueError, match="dq_a"):
        p95_ratio_interval(ref[:-1], ref, ref, t)
    with pytest.raises(ValueError, match="t"):
        p95_ratio_interval(ref, ref, ref, t[:-1])
    with pytest.raises(ValueError, match="block_s"):
        p95_ratio_interval(ref, ref, ref, t, block_s=0.0)
