"""First swing-ups in lock-step when a reading is older than its stamp by a random age.

The fake client of ``dp-bringup hardware --fake-client`` (and, by the recordings, the real
cell) answers a request with the state of its last internal cycle, so a reading is 0-2.5 ms
older than its stamp, by an amount that changes from sample to sample when the loop's wake-ups
jitter.  The lock-step plant samples exactly at the stamp unless ``reading_age_max_s`` is set.
For each robot and each maximum age A, ``--seeds`` 10-s trials of the product's controller (as
``dp-bringup robustness`` builds it: startup identification, NMPC with recovery) on the shipped
plant with ``SimPlant.reading_age_max_s`` = A; a trial succeeds on the robustness benchmark's
test (true state at 10 s in the box, passive torque 0, no platform exception, |main| <= 0.13
N m).  Prints successes, the box entered at all, and the seeds that failed.

    .venv/bin/python benchmarks/reading_age.py [--robots pendubot acrobot] [--ages-ms 0 2.5 5]
        [--seeds 20] [--jobs 2] [--plant '{"jitter_replay": "cell202"}']
        [--estimator '{"kin_sigma_t_s": 0.001}']
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def trial(args: tuple[str, float, int, dict, dict]) -> tuple[str, float, int, bool, bool, str]:
    """(robot, age, seed, success, entered the box, failure reasons) of one trial."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import dp_model
    from dp_bringup import robustness as rb
    from dp_bringup.closed_loop import run_closed_loop
    from dp_estimator import EstimatorConfig, VelocityEstimator
    from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
    from dp_model.robots import MAIN_TORQUE_LIMIT_NM, get_robot

    robot, age_s, seed, plant_over, est_over = args
    params = dp_model.load_shipped()
    cfg = SimPlantConfig.from_yaml(robot=robot, seed=seed, reading_age_max_s=age_s, **plant_over)
    plant = SimPlant(cfg, params)
    spec = rb.TrialSpec(0, robot, "reading_age", {}, seed)
    ctrl = rb.build_controller(spec, params)
    try:
        log = run_closed_loop(plant, ctrl, rb.steps_for(cfg, rb.DURATION_S) * cfg.period_s,
                              VelocityEstimator(EstimatorConfig(**est_over)))
    finally:
        ctrl.close()
    r = get_robot(robot)
    box = np.array(rb.BOX)
    reached = plant.t >= rb.DURATION_S - 1e-9
    checks = {"final_state": bool(np.all(rb._box_error(plant.x)[0] < box)) and reached,
              "exception": plant.exception is None,
              "passive_torque": bool(np.all(log.u[:, r.passive] == 0.0)),
              "torque_limit": float(np.abs(log.u[:, r.active]).max()) <= MAIN_TORQUE_LIMIT_NM + 1e-12}
    entered = bool(np.all(rb._box_error(log.x_true) < box, axis=1).any())
    failed = ",".join(k for k, ok in checks.items() if not ok)
    return robot, age_s, seed, not failed, entered, failed


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", nargs="+", default=["pendubot", "acrobot"])
    ap.add_argument("--ages-ms", nargs="+", type=float, default=[0.0, 2.5, 5.0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--plant", type=json.loads, default={}, help="JSON object of SimPlantConfig overrides")
    ap.add_argument("--estimator", type=json.loads, default={},
                    help="JSON object of EstimatorConfig overrides")
    a = ap.parse_args(argv)
    jobs = [(r, ms / 1e3, s, a.plant, a.estimator)
            for r in a.robots for ms in a.ages_ms for s in range(a.seeds)]
    with mp.get_context("spawn").Pool(a.jobs) as pool:
        results = pool.map(trial, jobs, chunksize=1)
    print(f"lock-step, shipped plant{' + ' + json.dumps(a.plant) if a.plant else ''}, estimator "
          f"{json.dumps(a.estimator) if a.estimator else 'default'}, {a.seeds} seeds; reading age ~ U(0, A)")
    print(f"{'robot':>9s} {'A ms':>5s} {'success':>8s} {'entered':>8s}  failed seeds (reasons)")
    for r in a.robots:
        for ms in a.ages_ms:
            rows = [x for x in results if x[0] == r and x[1] == ms / 1e3]
            fails = " ".join(f"{x[2]}({x[5]})" for x in rows if not x[3])
            print(f"{r:>9s} {ms:5.1f} {sum(x[3] for x in rows):4d}/{len(rows):<3d} "
                  f"{sum(x[4] for x in rows):4d}/{len(rows):<3d}  {fails}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
