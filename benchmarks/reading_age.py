"""First swing-ups in lock-step when a reading is older than its stamp by a random age.

The fake client of ``dp-bringup hardware --fake-client`` (and, by the recordings, the real
cell) answers a request with the state of its last internal cycle, so a reading is 0-2.5 ms
older than its stamp, by an amount that changes from sample to sample when the loop's wake-ups
jitter.  The lock-step plant samples exactly at the stamp unless ``reading_age_max_s`` is set.
For each robot and each maximum age A, ``--seeds`` 10-s trials of ``dp-bringup robustness``
(``robustness.run_trial``: the product's controller with startup identification and recovery,
its success test) on the shipped plant with the perturbation ``reading_age_max_s`` = A, plus
``--perturb`` (other robustness knobs) and ``--estimator`` (EstimatorConfig overrides).
Prints successes, the box entered at all, and the seeds that failed.

    .venv/bin/python benchmarks/reading_age.py [--robots pendubot acrobot] [--ages-ms 0 2.5 5]
        [--seeds 20] [--jobs 2] [--perturb '{"jitter_scale": 1.0}']
        [--estimator '{"kin_sigma_t_s": 0.001}']
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def trial(args: tuple[str, float, int, dict, dict]) -> tuple[str, float, int, bool, bool, str, bool]:
    """(robot, age, seed, success, entered the box, failure reasons, held at the first swing-up)
    of one trial."""
    from dp_bringup import robustness as rb

    robot, age_s, seed, perturb, est_over = args
    spec = rb.TrialSpec(0, robot, "reading_age", {**perturb, "reading_age_max_s": age_s}, seed,
                        estimator_overrides=est_over)
    r = rb.run_trial(spec)
    if "error" in r:
        raise RuntimeError(f"{spec.name}: {r['error']}")
    return (robot, age_s, seed, r["success"], r["entered_box"], ",".join(r["failures"]),
            r["first_attempt"])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", nargs="+", default=["pendubot", "acrobot"])
    ap.add_argument("--ages-ms", nargs="+", type=float, default=[0.0, 2.5, 5.0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--perturb", type=json.loads, default={},
                    help="JSON object of other robustness knobs (dp_bringup.robustness.KNOBS)")
    ap.add_argument("--estimator", type=json.loads, default={},
                    help="JSON object of EstimatorConfig overrides")
    a = ap.parse_args(argv)
    jobs = [(r, ms / 1e3, s, a.perturb, a.estimator)
            for r in a.robots for ms in a.ages_ms for s in range(a.seeds)]
    with mp.get_context("spawn").Pool(a.jobs) as pool:
        results = pool.map(trial, jobs, chunksize=1)
    print(f"lock-step, shipped plant{' + ' + json.dumps(a.perturb) if a.perturb else ''}, estimator "
          f"{json.dumps(a.estimator) if a.estimator else 'default'}, {a.seeds} seeds; reading age ~ U(0, A)")
    print(f"{'robot':>9s} {'A ms':>5s} {'success':>8s} {'first':>8s} {'entered':>8s}  failed seeds "
          "(reasons); first: held at the first swing-up, no retry")
    for r in a.robots:
        for ms in a.ages_ms:
            rows = [x for x in results if x[0] == r and x[1] == ms / 1e3]
            fails = " ".join(f"{x[2]}({x[5]})" for x in rows if not x[3])
            print(f"{r:>9s} {ms:5.1f} {sum(x[3] for x in rows):4d}/{len(rows):<3d} "
                  f"{sum(x[6] for x in rows):4d}/{len(rows):<3d} "
                  f"{sum(x[4] for x in rows):4d}/{len(rows):<3d}  {fails}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
