"""Velocity error p95 of raw hardware velocity, ``seed`` and the default estimator on cell 202.

Usage: ``python benchmarks/estimator_real.py [DATA_DIR] [--params cell203|PATH]``

Replays every free swing and chirp of the cell-202 recordings (never copied into the repo)
through both methods and prints, per recording, the p95 of |dq - dq_ref| pooled over samples
and joints (dq_ref = zero-phase smoothed derivative of the recorded positions, see
``dp_estimator.evaluation``), plus the mean time per ``update`` call of each method.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dp_estimator import EstimatorConfig, VelocityEstimator  # noqa: E402
from dp_estimator.evaluation import iter_recordings, replay, velocity_p95  # noqa: E402
from dp_sysid.recordings import cell_dir  # noqa: E402

DEFAULT_DATA = cell_dir(202)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="?", default=str(DEFAULT_DATA))
    ap.add_argument("--params", default=None, help="model of the Kalman filter (default: config)")
    a = ap.parse_args(argv)
    if not Path(a.data).is_dir():
        print(f"data folder not found: {a.data}")
        return 2
    default = EstimatorConfig()
    if a.params:
        default = replace(default, params=a.params)
    seed = EstimatorConfig(method="seed")
    print(f"default method: {default.method} (model {default.params})")
    print(f"{'recording':58s} {'n':>5s} {'raw hw':>7s} {'seed':>7s} {default.method:>7s}   max|dq|")
    rows, times = [], {"seed": [], "default": []}
    for rec, ref in iter_recordings(a.data):
        _, dq_seed, t_seed = replay(VelocityEstimator(seed), rec)
        _, dq_def, t_def = replay(VelocityEstimator(default), rec)
        times["seed"].append(t_seed)
        times["default"].append(t_def)
        row = (velocity_p95(rec.dq, ref), velocity_p95(dq_seed, ref), velocity_p95(dq_def, ref))
        rows.append(row)
        print(f"{rec.name:58s} {rec.t.size:5d} {row[0]:7.3f} {row[1]:7.3f} {row[2]:7.3f}   "
              f"{np.abs(dq_def).max():6.1f}")
    m = np.mean(rows, axis=0)
    print(f"{'mean':58s} {'':5s} {m[0]:7.3f} {m[1]:7.3f} {m[2]:7.3f}")
    print("p95 in rad/s, pooled over samples and both joints")
    print(f"mean time per update: seed {np.mean(times['seed']) * 1e6:.1f} us, "
          f"{default.method} {np.mean(times['default']) * 1e6:.1f} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
