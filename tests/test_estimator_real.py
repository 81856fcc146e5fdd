"""Estimator on real CloudPendulum cell-202 recordings: default beats raw and seed."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import need_cell202

from dp_estimator import EstimatorConfig, VelocityEstimator
from dp_estimator.evaluation import iter_recordings, replay, velocity_p95

pytestmark = [pytest.mark.data, pytest.mark.closed_loop]


def test_default_beats_raw_and_seed_on_cell202():
    folder = need_cell202()
    rows, groups = [], set()
    for rec, ref in iter_recordings(folder):
        groups.add(rec.group)
        _, dq_def, _ = replay(VelocityEstimator(), rec)
        _, dq_seed, _ = replay(VelocityEstimator(EstimatorConfig(method="seed")), rec)
        assert np.all(np.isfinite(dq_def)) and np.all(np.isfinite(dq_seed)), rec.name
        assert np.abs(dq_def).max() <= 60.0, rec.name
        rows.append((rec.name, velocity_p95(rec.dq, ref), velocity_p95(dq_seed, ref),
                     velocity_p95(dq_def, ref)))
    assert {"free", "exc"} <= groups and len(rows) >= 10
    for name, raw, seed, default in rows:
        assert default < raw and default < seed, (name, raw, seed, default)
    mean = np.mean([r[1:] for r in rows], axis=0)
    assert mean[2] < 0.9 * mean[0], mean
