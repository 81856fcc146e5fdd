"""The default estimator against what it cannot know exactly, in simulation (no ROS): the
hardware velocity's true lag (SimPlant ``velocity_lag_s`` 0-6 ms, the estimator starts from
its own assumption and estimates it) and a torque timing error of one sample either way.
The grid itself: ``python benchmarks/estimator_real.py --sim-grid``.

One of issue 19's targets is not reached by the shipped default (its lag prior was chosen on
the real recordings, docs/velocity_estimator.md): it is marked ``xfail(strict=True)`` with the
measured figures, so reaching it shows as XPASS. The option ``lag_source="regression"``
(decision 0054) reaches it, and is tested here too; it is not the default because it cost first
swing-ups under a reading age and in the Monte Carlo. The first swing-up at every lag and
torque timing is reached since the Kalman part's acceleration noise was chosen by leave-one-out
(docs/decisions/0023-measured-velocity-noise.md)."""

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


@pytest.mark.xfail(strict=True, reason="issue 19 target not reached (measured): p95 0.099 / "
                   "0.125 / 0.279 rad/s at true lags 0 / 3 / 6 ms against 0.054 / 0.109 / 0.238 "
                   "with the true lag told")
@pytest.mark.parametrize("lag_s", LAGS_S)
def test_velocity_p95_close_to_the_estimator_told_the_true_lag(runs, lag_s):
    ours = runs[(lag_s, 0)]["p95"]
    told = sim_swing_up("acrobot", lag_s, 0, _matched(lag_s))["p95"]
    assert ours <= 1.10 * told, (lag_s, ours, told)


@pytest.mark.parametrize("lag_s", LAGS_S)
def test_velocity_p95_within_a_third_of_the_estimator_told_the_true_lag(runs, lag_s):
    """What the default does reach: within 33 % at 3 and 6 ms, within a factor 2 at 0 ms."""
    ours = runs[(lag_s, 0)]["p95"]
    told = sim_swing_up("acrobot", lag_s, 0, _matched(lag_s))["p95"]
    assert ours <= (2.0 if lag_s == 0.0 else 1.33) * told, (lag_s, ours, told)


@pytest.mark.parametrize("lag_s", LAGS_S)
def test_the_lag_regression_option_is_within_10_percent_of_the_true_lag_told(lag_s):
    """``lag_source="regression"`` (decision 0054): the issue's 10 %, and the swing-up held."""
    r = sim_swing_up("acrobot", lag_s, 0, EstimatorConfig(lag_source="regression"))
    told = sim_swing_up("acrobot", lag_s, 0, _matched(lag_s))["p95"]
    assert r["exception"] is None and r["upright"], r
    assert r["p95"] <= 1.10 * told, (lag_s, r["p95"], told)
