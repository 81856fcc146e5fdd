"""Swing-up success of the shipped controller against plant variations (no ROS, lock-step).

The controller is what the benchmark runs (``dp_nmpc.factory.build_controller``: shipped cell-203
model, reference, NMPC and recovery config); the plant varies: nominal, one group of base
parameters scaled (inertias P1 P2 P3 P6, gravity terms P4 P5, friction b cf d), and the
benchmark cells of ``dp_bringup/protocols/cells.yaml`` with their sensor settings.  A run lasts
10 s from hanging at rest (the identification before the swing-up included, unless
``--no-startup``) and is a success when the first swing-up ends upright (wrapped |q1 - pi| < 0.1
and |q2| < 0.1 rad at the end, one swing-up, no platform exception).

Usage: .venv/bin/python benchmarks/swingup_robustness.py [--robot acrobot pendubot]
       [--seeds 8] [--cases nominal inertia1.05 ... 201 202 203 204] [--nmpc '{"velocity_max_rad_s": 22}']
       [--no-startup]
"""

from __future__ import annotations

import argparse
import json

import dp_model
from dp_bringup.benchmark import CellUnavailable, cell_params, load_cells
from dp_bringup.closed_loop import run_closed_loop
from dp_estimator import EstimatorConfig, VelocityEstimator
from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
from dp_nmpc.factory import build_controller

SCALED = {
    "nominal": {},
    "inertia1.05": {"inertia": 1.05}, "inertia0.95": {"inertia": 0.95},
    "gravity1.05": {"gravity": 1.05}, "gravity0.95": {"gravity": 0.95},
    "friction2": {"friction": 2.0}, "friction0.5": {"friction": 0.5},
}
DEFAULT_CASES = [*SCALED, "201", "202", "203", "204"]


def case_spec(name: str, cells: dict[int, dict]) -> dict:
    if name in SCALED:
        return {"params": "shipped", "scale": SCALED[name]}
    return cells[int(name)]


DURATION_S = 10.0


def run_case(robot: str, spec: dict, seeds: int, nmpc: dict, recovery: dict | None = None,
             startup: bool | None = None) -> tuple[int, int, list[str]]:
    """(successes, runs, failure reasons) over ``seeds`` plant seeds."""
    plant_params = cell_params(0, spec)
    ok, why = 0, []
    for seed in range(seeds):
        plant = SimPlant(SimPlantConfig(robot=robot, seed=seed, **(spec.get("plant") or {})), plant_params)
        ctrl = build_controller(robot, "compliant", dp_model.load_shipped(), nmpc=nmpc,
                                recovery=recovery or {}, startup=startup)
        log = run_closed_loop(plant, ctrl, DURATION_S, VelocityEstimator(EstimatorConfig()))
        rec = ctrl.record()
        ctrl.close()
        e1, e2 = log.final_error()
        if log.exception is None and e1 < 0.1 and e2 < 0.1 and rec.swing_ups == 1:
            ok += 1
        else:
            lost = [tr for tr in rec.transitions if tr["to"] == "BRAKE" and tr["reason"] != "start"]
            why.append(log.exception or (f"{lost[0]['reason']} at {lost[0]['t']:.2f} s" if lost
                                         else f"final error {e1:.2f}, {e2:.2f} rad"))
    return ok, seeds, why


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robot", nargs="+", default=["acrobot", "pendubot"])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--cases", nargs="+", default=DEFAULT_CASES)
    ap.add_argument("--nmpc", default="{}", help="JSON object of NmpcConfig overrides")
    ap.add_argument("--recovery", default="{}", help="JSON object of RecoveryConfig overrides")
    ap.add_argument("--startup", action=argparse.BooleanOptionalAction, default=None,
                    help="identification before the first swing-up (default: the robot file, on)")
    ap.add_argument("--verbose", action="store_true", help="print each failure's reason")
    a = ap.parse_args()
    nmpc = json.loads(a.nmpc)
    cells = load_cells()
    print(f"swing-up success over {a.seeds} seeds (controller: shipped cell-203; NMPC overrides {nmpc})")
    print(f"{'case':<13}" + "".join(f"{r:>12}" for r in a.robot))
    totals = {r: [0, 0] for r in a.robot}
    for name in a.cases:
        row = f"{name:<13}"
        for robot in a.robot:
            try:
                ok, n, why = run_case(robot, case_spec(name, cells), a.seeds, nmpc, json.loads(a.recovery),
                                      a.startup)
            except CellUnavailable as e:
                row += f"{'n/a':>12}"
                print(f"  ({e})")
                continue
            totals[robot][0] += ok
            totals[robot][1] += n
            row += f"{f'{ok}/{n}':>12}"
            if a.verbose:
                for w in why:
                    print(f"    {robot} {name}: {w}")
        print(row, flush=True)
    print(f"{'all':<13}" + "".join(f"{f'{t[0]}/{t[1]}':>12}" for t in totals.values()))
    print("rate        " + "".join(f"{t[0] / max(t[1], 1):>12.0%}" for t in totals.values()))


if __name__ == "__main__":
    main()
