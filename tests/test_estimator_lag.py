"""The default estimator against what it cannot know exactly, in simulation (no ROS): the
hardware velocity's true lag (SimPlant ``velocity_lag_s`` 0-6 ms, the estimator starts from
its own assumption and estimates it) and a torque timing error of one sample either way.
The grid itself: ``python benchmarks/estimator_real.py --sim-grid``.

One of issue 19's targets, the velocity p95 within 10 % of the estimator told the true lag, is
reached by the shipped default (decision 0064) at 3 ms and not at 0 and 6 ms: those are marked
``xfail(strict=True)`` with the measured figures, so reaching them shows as XPASS. The option
``lag_source="regression"`` with the fused estimator (decision 0054) reaches it at all three,
and is tested here too; it is not the default because it cost first swing-ups under a reading
age and in the Monte Carlo. The first swing-up at every lag and torque timing is reached."""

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


#: The default until decision 0064, where the lag regression was measured (decision 0054).
FUSED_0063 = EstimatorConfig(method="fused", sigma_acc_fast_factor=1.0, sigma_age_s=0.0)


def _matched(lag_s: float, base: EstimatorConfig | None = None) -> EstimatorConfig:
    """``base`` (the default) told the true lag (and not estimating it): the best-matching
    assumption."""
    return replace(base or EstimatorConfig(), hw_lag_s=lag_s, kin_hw_lag_s=lag_s, estimate_lag=False,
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


_MISSED = ("issue 19 target not reached at this lag (measured, decision 0064): p95 0.049 / 0.082 "
           "rad/s at true lags 0 / 6 ms against 0.038 / 0.068 with the true lag told")


@pytest.mark.parametrize("lag_s", [
    pytest.param(LAGS_S[0], marks=pytest.mark.xfail(strict=True, reason=_MISSED)),
    LAGS_S[1],
    pytest.param(LAGS_S[2], marks=pytest.mark.xfail(strict=True, reason=_MISSED))])
def test_velocity_p95_close_to_the_estimator_told_the_true_lag(runs, lag_s):
    """Within 10 % of the same estimator told the true lag (and not estimating it)."""
    ours = runs[(lag_s, 0)]["p95"]
    told = sim_swing_up("acrobot", lag_s, 0, _matched(lag_s))["p95"]
    assert ours <= 1.10 * told, (lag_s, ours, told)


@pytest.mark.parametrize("lag_s", LAGS_S)
def test_velocity_p95_within_a_third_of_the_estimator_told_the_true_lag(runs, lag_s):
    """What the default does reach everywhere: within a third of the lag told (1.29 at 0 ms,
    1.20 at 6 ms; decision 0064)."""
    ours = runs[(lag_s, 0)]["p95"]
    told = sim_swing_up("acrobot", lag_s, 0, _matched(lag_s))["p95"]
    assert ours <= 1.33 * told, (lag_s, ours, told)


@pytest.mark.parametrize("lag_s", LAGS_S)
def test_the_lag_regression_option_is_within_10_percent_of_the_true_lag_told(lag_s):
    """``lag_source="regression"`` with the fused estimator (decision 0054): the issue's 10 %,
    and the swing-up held."""
    r = sim_swing_up("acrobot", lag_s, 0, replace(FUSED_0063, lag_source="regression"))
    told = sim_swing_up("acrobot", lag_s, 0, _matched(lag_s, FUSED_0063))["p95"]
    assert r["exception"] is None and r["upright"], r
    assert r["p95"] <= 1.10 * told, (lag_s, r["p95"], told)
