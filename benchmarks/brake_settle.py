"""How long the recovery brake takes to settle the pendulum hanging at rest (no ROS, lock-step).

From three release states (q1, q2, dq1, dq2) = (0.5, 0, 0, 0), (0.2, 0.6, 2, -5), (-0.4, 0.3, -1, 4)
on plants with one perturbation each (robustness knobs), the controller starts in BRAKE (it is not
at rest) and the time of its first SWING_UP (settled hanging at rest) is printed; "never" within
8 s.  Decision 0005 cites this.

Usage: .venv/bin/python benchmarks/brake_settle.py [--robot acrobot]
       [--recovery '{"counter_pump_kp_nm_rad": 0.03}']
"""

from __future__ import annotations

import argparse
import json

import dp_model
from dp_bringup import robustness as rb
from dp_bringup.closed_loop import run_closed_loop
from dp_estimator import EstimatorConfig, VelocityEstimator
from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
from dp_nmpc.factory import build_controller

RELEASES = ([0.5, 0.0, 0.0, 0.0], [0.2, 0.6, 2.0, -5.0], [-0.4, 0.3, -1.0, 4.0])
CASES = ({}, {"measurement_delay_steps": 2.0}, {"torque_time_constant_s": 0.01}, {"velocity_lag_s": 0.0045},
         {"friction": 0.5}, {"velocity_noise_rad_s": 0.2},
         {"measurement_delay_steps": 2.0, "torque_time_constant_s": 0.008, "velocity_lag_s": 0.003,
          "velocity_noise_rad_s": 0.1})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robot", default="acrobot", choices=("acrobot", "pendubot"))
    ap.add_argument("--recovery", default="{}", help="JSON object of RecoveryConfig overrides")
    a = ap.parse_args()
    nominal = dp_model.load_shipped()
    for pert in CASES:
        out = []
        for x0 in RELEASES:
            params, over = rb.plant_setup(pert, nominal)
            cfg = SimPlantConfig.from_yaml(robot=a.robot, seed=1, initial_state=x0, **over)
            plant = SimPlant(cfg, params)
            ctrl = build_controller(a.robot, "compliant", nominal, startup=False,
                                    recovery=json.loads(a.recovery))
            run_closed_loop(plant, ctrl, 8.0, VelocityEstimator(EstimatorConfig()))
            sw = [tr["t"] for tr in ctrl.record().transitions if tr["to"] == "SWING_UP"]
            out.append(f"{sw[0]:.2f} s" if sw else "never")
        print(f"{json.dumps(pert) or 'nominal':<110} settled at {', '.join(out)}", flush=True)


if __name__ == "__main__":
    main()
