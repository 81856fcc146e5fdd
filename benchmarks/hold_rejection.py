"""Which pushes and pulses the upright hold rejects (lock-step, shipped cell-203 plant and model).

The shipped controller (``dp_nmpc.factory.build_controller``: NMPC + recovery) swings up; at 6 s,
in the hold, one disturbance of the ``default`` protocol's kinds: a velocity push of 0.25-3
rad/s on either joint (both signs) or the passive-joint pulse (+-15 mN m, 0.1 s).  A case is
``ok`` when the hold never gave up (no BRAKE) and the pendulum is upright 3 s later (wrapped
|q1 - pi|, |q2| < 0.1 rad); ``LOST`` when the recovery braked; ``off`` when it did not brake but
is not upright.  Final errors (rad) in brackets.

    .venv/bin/python benchmarks/hold_rejection.py --robot acrobot [--recovery '{"hold_stuck_s": 0}']
        [--nmpc '{"Q": [120, 5, 2, 2]}'] [--cell 202 --model plant]

Measured 2026-12-13, acrobot: 6/22 with the shipped config (both pulses, the q2 -0.25 and
+-3 rad/s and the q1 -1 rad/s pushes); 1/22 with the earlier hold tolerances
(``--recovery '{"hold_q1_tol_rad": 0.5, "hold_q2_tol_rad": 0.6, "hold_stuck_s": 0}'``).  With
``'{"hold_q2_tol_rad": 3.2, "hold_q1_tol_rad": 2.0, "hold_stuck_s": 0}'`` 12 cases end ``off``
near (0.34, 1.6): the hold's RTI settles into a bent-elbow balance (centre of mass over the
passive shoulder, the elbow held against gravity) and stays; the shipped ``hold_stuck_s``
brakes those after 1 s.  Pendubot 8/22.

Measured 2026-12-18 on an AMD EPYC (cd4c39f; decision 0037): acrobot 10/22 on the cell-203
plant.  On the cell-202 plant (``--cell 202``): 15/22 with ``--model plant``, 2/22 with the
startup fit the benchmark had then (b2 pinned at 1.5e-6 N m s/rad by its prior, cf2 32 % high).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import dp_model
from dp_bringup.benchmark import cell_params, load_cells
from dp_bringup.closed_loop import run_closed_loop
from dp_estimator import EstimatorConfig, VelocityEstimator
from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
from dp_model.robots import MAIN_TORQUE_LIMIT_NM, get_robot
from dp_nmpc.factory import build_controller, rescaled_reference
from dp_reference.reference_file import load_shipped_reference

T_DISTURBANCE_S = 6.0
AFTER_S = 3.0


def cases(robot: str) -> list[tuple[str, dict]]:
    out = []
    for j in (0, 1):
        for m in (0.25, 0.5, 1.0, 2.0, 3.0):
            for s in (1, -1):
                dq = [0.0, 0.0]
                dq[j] = s * m
                out.append((f"push q{j + 1} {s * m:+.2f}", {"kind": "push", "t": T_DISTURBANCE_S, "dq": dq}))
    for s in (1, -1):
        out.append((f"pulse {s * 15:+d} mNm", {"kind": "pulse", "t": T_DISTURBANCE_S,
                                               "joint": get_robot(robot).passive, "duration_s": 0.1,
                                               "torque_nm": s * 0.015}))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", choices=("acrobot", "pendubot"), default="acrobot")
    ap.add_argument("--recovery", default="{}", help="RecoveryConfig overrides (JSON)")
    ap.add_argument("--nmpc", default="{}", help="NMPC config overrides (JSON)")
    ap.add_argument("--seed", type=int, default=1, help="plant noise seed")
    ap.add_argument("--cell", type=int, default=None,
                    help="plant of this benchmark cell (dp_bringup/protocols/cells.yaml: parameters, "
                         "noise, latencies); default: the shipped cell-203 plant, default sensor")
    ap.add_argument("--model", default="shipped",
                    help="the controller's model: 'shipped' (cell 203), 'plant' (the plant's own: a "
                         "perfect identification) or a JSON file with P1..d2 (e.g. a startup fit)")
    a = ap.parse_args()
    recovery, nmpc = json.loads(a.recovery), json.loads(a.nmpc)
    nominal = dp_model.load_shipped()
    plant_params, plant_kw = nominal, {}
    if a.cell is not None:
        spec = load_cells()[a.cell]
        plant_params, plant_kw = cell_params(a.cell, spec), dict(spec.get("plant") or {})
    if a.model in ("shipped", "plant"):
        model = plant_params if a.model == "plant" else nominal
    else:
        doc = json.loads(Path(a.model).read_text())
        model = dp_model.BaseParams(**{n: float(doc.get("params", doc)[n]) for n in dp_model.PARAM_NAMES})
    reference: dict = {}             # the shipped reference (shipped model), else re-scaled to the model
    if a.model != "shipped":
        ref = load_shipped_reference(a.robot, "compliant", params=nominal)
        X, U, n_up = rescaled_reference((ref.X, ref.U, ref.dt), ref.swing_up_nodes, nominal, model,
                                        MAIN_TORQUE_LIMIT_NM)
        reference = {"reference": (X, U, ref.dt), "swing_up_nodes": n_up}
    ok = 0
    all_cases = cases(a.robot)
    for name, d in all_cases:
        plant = SimPlant(SimPlantConfig(robot=a.robot, seed=a.seed, disturbances=json.dumps([d]), **plant_kw),
                         plant_params)
        # The pushes are timed from the swing-up's start: no identification before it.
        est = VelocityEstimator(EstimatorConfig())
        if a.model != "shipped":
            est.set_params(model)
        ctrl = build_controller(a.robot, "compliant", model, recovery=recovery, nmpc=nmpc, startup=False,
                                **reference)
        log = run_closed_loop(plant, ctrl, T_DISTURBANCE_S + AFTER_S, est)
        braked = any(tr["to"] == "BRAKE" for tr in ctrl.transitions)
        e1, e2 = log.final_error()
        upright = log.exception is None and e1 < 0.1 and e2 < 0.1
        verdict = "LOST" if braked else ("ok" if upright else "off")
        ok += verdict == "ok"
        peak = float(np.abs(log.x_true[:, 2:]).max())
        print(f"{name:18s} {verdict:4s} ({e1:.2f}, {e2:.2f}) rad, peak |dq| {peak:.1f} rad/s"
              + (f", exception {log.exception}" if log.exception else ""), flush=True)
    where = "cell-203 plant" if a.cell is None else f"cell-{a.cell} plant"
    print(f"{a.robot}: {ok}/{len(all_cases)} rejected ({where}, model {a.model}, recovery {recovery}, "
          f"nmpc {nmpc})")


if __name__ == "__main__":
    main()
