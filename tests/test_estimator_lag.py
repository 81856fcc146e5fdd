"""The default estimator against what it cannot know exactly, in simulation (no ROS): the
hardware velocity's true lag (SimPlant ``velocity_lag_s`` 0-6 ms; the estimator starts from its
prior and estimates the lag by its regression, decision 0054) and a torque timing error of one
sample either way. The grid itself: ``python benchmarks/estimator_real.py --sim-grid``.

Issue 19's targets: the first swing-up at every lag and torque timing, and a velocity error
within 10 % of an estimator told the true lag (reached since the lag regression; with the lag
as a filter state, 7-83 % above, docs/velocity_estimator.md)."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from estimator_real import sim_swing_up  # noqa: E402

from dp_estimator import EstimatorConfig  # noqa: E402

pytestmark = pytest.mark.closed_loop

LAGS_S = (0.0, 0.003, 0.006)


def _matched(lag_s: float) -> EstimatorConfig:
    """The default told the true lag (and not estimating it): the best-matching assumption."""
    return replace(EstimatorConfig(), hw_lag_s=lag_s, kin_hw_lag_s=lag_s, estimate_lag=False,
                   kin_sigma_lag0_s=0.0, kin_lag_rate=0.0, lag_source="filter")


@pytest.fixture(scope="module")
def runs():
    return {(lag, shift): sim_swing_up("acrobot", lag, shift)
            for lag in LAGS_S for shift in (-1, 0, 1)}


@pytest.mark.parametrize("lag_s", LAGS_S)
@pytest.mark.parametrize("shift", [pytest.param(-1, id="late"), pytest.param(0, id="exact"),
                                   pytest.param(1, id="early")])
def test_acrobot_first_swing_up_at_every_lag_and_torque_timing(runs, lag_s, shift):
    r = runs[(lag_s, shift)]
    assert r["exception"] is None, r
    assert r["upright"], r


@pytest.mark.parametrize("lag_s", LAGS_S)
def test_velocity_p95_close_to_the_estimator_told_the_true_lag(runs, lag_s):
    ours = runs[(lag_s, 0)]["p95"]
    told = sim_swing_up("acrobot", lag_s, 0, _matched(lag_s))["p95"]
    assert ours <= 1.10 * told, (lag_s, ours, told)
