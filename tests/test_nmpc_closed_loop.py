"""Compliant swing-up and 3-s hold against SimPlant (default realism), no ROS.

SimPlant defaults: encoder quantisation 2 pi / 65536, white velocity noise, one period of
command latency; the controller sees the default Kalman estimator's output.
"""

from __future__ import annotations

import numpy as np
import pytest

import dp_model
from dp_bringup.closed_loop import run_closed_loop
from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
from dp_model.robots import get_robot
from dp_nmpc import RtiController, load_config
from dp_reference.reference_file import load_shipped_reference

pytestmark = pytest.mark.closed_loop

PARAMS = dp_model.load_shipped()
INERTIA_GRAVITY = ("P1", "P2", "P3", "P4", "P5", "P6")


def _swing_up(robot: str, plant_scale: float = 1.0, seed: int = 0):
    ref = load_shipped_reference(robot, "compliant", PARAMS)
    ctrl = RtiController(PARAMS, ref.X, ref.U, ref.dt, load_config(robot, "compliant"))
    plant_params = PARAMS.scaled(**{k: plant_scale for k in INERTIA_GRAVITY})
    plant = SimPlant(SimPlantConfig.from_yaml(robot=robot, seed=seed), plant_params)
    log = run_closed_loop(plant, ctrl, ref.X.shape[1] * ref.dt)
    return ref, ctrl, log


def _check(robot, ref, ctrl, log, tol_rad: float = 0.01):
    assert log.exception is None, log.exception
    n_expected = round(ref.X.shape[1] * ref.dt / 0.0025)
    assert len(log.t) == n_expected               # the whole swing-up and the 3-s hold ran
    passive = get_robot(robot).passive
    assert np.all(log.u[:, passive] == 0.0)         # identically zero, not just small
    assert int((log.status != 0).sum()) == 0        # no failed solves in a nominal run
    e1, e2 = log.final_error()
    assert e1 < tol_rad and e2 < tol_rad, (e1, e2)


@pytest.mark.parametrize("robot", ["pendubot", "acrobot"])
def test_compliant_swing_up_and_hold(robot):
    _check(robot, *_swing_up(robot))


@pytest.mark.parametrize("scale", [1.05, 0.95])
@pytest.mark.parametrize("robot", ["pendubot", "acrobot"])
def test_compliant_swing_up_with_mismatched_plant(robot, scale):
    """Plant P1..P6 all +5 % / all -5 % off the controller's cell-203 model. The hold has no
    integral action, so the model error leaves a static offset: pendubot 0.004-0.010 rad at +5 %
    and 0.007-0.010 at -5 % with the estimators of decisions 0050 and 0064 (box: 0.1 rad)."""
    _check(robot, *_swing_up(robot, scale), tol_rad=0.015)
