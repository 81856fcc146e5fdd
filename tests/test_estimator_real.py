"""Estimator on real CloudPendulum cell-202 recordings (skipped where ../shared is absent).

Reference: the zero-phase derivative of the recorded positions (dp_estimator.evaluation).
The default's settings come from the open-loop recordings only (dp_estimator.tuning), so the
closed-loop run is data it was never tuned on.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import need_cell202

from dp_estimator import EstimatorConfig, VelocityEstimator
from dp_estimator.evaluation import (
    FAST_RAD_S,
    iter_recordings,
    load_closed_loop_runs,
    reference_velocity,
    replay,
    velocity_p95,
)

RUN = "ctrlrun_pendubot_202_20260722-130036"

pytestmark = [pytest.mark.data, pytest.mark.closed_loop]


def _p95s(dq, ref):
    return velocity_p95(dq, ref), velocity_p95(dq, ref, fast_rad_s=FAST_RAD_S)


def test_default_beats_raw_and_spec_filter_on_the_closed_loop_run():
    runs = {r.name: r for r in load_closed_loop_runs(need_cell202())}
    if RUN not in runs:
        pytest.skip(f"{RUN}.npz not found in {need_cell202()}")
    rec = runs[RUN]
    ref = reference_velocity(rec.t, rec.q)
    _, dq_def, _ = replay(VelocityEstimator(), rec)
    _, dq_seed, _ = replay(VelocityEstimator(EstimatorConfig(method="seed")), rec)
    assert np.all(np.isfinite(dq_def))
    raw, seed, default = _p95s(rec.dq, ref), _p95s(dq_seed, ref), _p95s(dq_def, ref)
    # the spec's filter replayed here is the one the recorded controller ran
    np.testing.assert_allclose(_p95s(rec.dq_recorded, ref), seed, rtol=0.05)
    for i, what in enumerate(("pooled", "fast (|dq| > 10 rad/s)")):
        assert default[i] < raw[i] and default[i] < seed[i], (what, raw, seed, default)


def test_default_beats_raw_and_spec_filter_pooled_on_the_open_loop_sets():
    folder = need_cell202()
    rows, groups = [], set()
    for rec, ref in iter_recordings(folder):
        groups.add(rec.group)
        _, dq_def, _ = replay(VelocityEstimator(), rec)
        _, dq_seed, _ = replay(VelocityEstimator(EstimatorConfig(method="seed")), rec)
        assert np.all(np.isfinite(dq_def)) and np.abs(dq_def).max() <= 60.0, rec.name
        rows.append((rec.name, velocity_p95(rec.dq, ref), velocity_p95(dq_seed, ref),
                     velocity_p95(dq_def, ref)))
    assert {"free", "exc"} <= groups and len(rows) >= 10
    for name, raw, seed, default in rows:
        assert default < raw and default < seed, (name, raw, seed, default)
    mean = np.mean([r[1:] for r in rows], axis=0)
    assert mean[2] < 0.85 * mean[0], mean
