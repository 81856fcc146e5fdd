"""Upper bound of an identification before the swing-up: the controller told the plant's own model.

For the quick grid's model cases (or ``--monte-carlo N`` combined draws of ``--mc-seed``), the
controller and the estimator get the *plant's* base parameters and the shipped reference re-timed
and re-scaled to them by the similarity transform (``dp_reference.rescale.scaled_reference``, no
OCP); no startup excitation.  Success as in ``dp-bringup robustness``.  Decision 0022 cites this.

Usage: .venv/bin/python benchmarks/startup_oracle.py --robot acrobot [--monte-carlo 10 --mc-seed 7]
"""

from __future__ import annotations

import argparse

import numpy as np

import dp_model
from dp_bringup import robustness as rb
from dp_bringup.closed_loop import run_closed_loop
from dp_estimator import EstimatorConfig, VelocityEstimator
from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
from dp_model.robots import MAIN_TORQUE_LIMIT_NM
from dp_nmpc.factory import build_controller, rescaled_reference
from dp_reference.reference_file import load_shipped_reference


def trial(robot: str, pert: dict, seed: int, oracle: bool) -> bool:
    nominal = dp_model.load_shipped()
    params, over = rb.plant_setup(pert, nominal)
    pcfg = SimPlantConfig.from_yaml(robot=robot, seed=seed, **over)
    plant = SimPlant(pcfg, params)
    est = VelocityEstimator(EstimatorConfig())
    if oracle:
        ref = load_shipped_reference(robot, "compliant", params=nominal)
        xh, uh, n_up = rescaled_reference((ref.X, ref.U, ref.dt), ref.swing_up_nodes, nominal, params,
                                          MAIN_TORQUE_LIMIT_NM)
        est.set_params(params)
        ctrl = build_controller(robot, "compliant", params, reference=(xh, uh, ref.dt), startup=False,
                                swing_up_nodes=n_up)
    else:
        ctrl = build_controller(robot, "compliant", nominal, startup=False)
    run_closed_loop(plant, ctrl, rb.steps_for(pcfg, rb.DURATION_S) * pcfg.period_s, est)
    ctrl.close()
    return bool(np.all(rb._box_error(plant.x)[0] < np.array(rb.BOX))) and plant.exception is None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robot", required=True, choices=("acrobot", "pendubot"))
    ap.add_argument("--monte-carlo", type=int, default=0)
    ap.add_argument("--mc-seed", type=int, default=7)
    a = ap.parse_args()
    if a.monte_carlo:
        r_i = ["acrobot", "pendubot"].index(a.robot)     # the draws of dp-bringup robustness
        rng = np.random.default_rng(np.random.SeedSequence([a.mc_seed, r_i, 1000]))
        cases = [rb.draw_combined(rng) for _ in range(a.monte_carlo)]
    else:
        cases = [{k: v} for k, v in rb.family_grid("model", quick=True)]
    n_o = n_n = 0
    for p in cases:
        o, n = trial(a.robot, p, 1, True), trial(a.robot, p, 1, False)
        n_o, n_n = n_o + o, n_n + n
        print(f"{p if len(p) < 3 else 'combined draw'}: plant's own model {o}, cell 203's {n}", flush=True)
    print(f"first-attempt success: plant's own model {n_o}/{len(cases)}, cell 203's {n_n}/{len(cases)}")


if __name__ == "__main__":
    main()
