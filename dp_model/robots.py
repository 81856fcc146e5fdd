"""Robot configurations (which joint is actuated), platform limits, the control period."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from .angles import wrap_angle, wrap_float  # noqa: F401 - re-exported (dp_model.wrap_angle)

RobotName = Literal["acrobot", "pendubot"]
Mode = Literal["compliant", "assisted"]

#: Platform limits of CloudPendulum (spec Table I).
PLATFORM_TORQUE_LIMIT_NM = 0.15
PLATFORM_VELOCITY_LIMIT_RAD_S = 50.0
#: Development-only passive-joint assist of the spec (forbidden in evaluation).
ASSIST_LIMIT_NM = 0.005
#: Deployed main-joint torque bound of the spec (the supervisor's and the NMPC's default).
MAIN_TORQUE_LIMIT_NM = 0.13
#: Control period of the stack (400 Hz; spec Table I).
CONTROL_PERIOD_S = 0.0025


@dataclass(frozen=True)
class Robot:
    """``active`` is the index of the driven joint (0 shoulder, 1 elbow)."""

    name: str
    active: int

    @property
    def passive(self) -> int:
        return 1 - self.active


ROBOTS: dict[str, Robot] = {"acrobot": Robot("acrobot", 1), "pendubot": Robot("pendubot", 0)}


def get_robot(name: str) -> Robot:
    try:
        return ROBOTS[name]
    except KeyError:
        raise ValueError(f"unknown robot '{name}'; expected one of {sorted(ROBOTS)}") from None


def passive_joint(robot: str) -> int:
    return get_robot(robot).passive


def torque_bounds(robot: str, mode: str = "compliant",
                  main_nm: float = MAIN_TORQUE_LIMIT_NM,
                  assist_nm: float = ASSIST_LIMIT_NM) -> np.ndarray:
    """Symmetric bounds (2,) N m: main joint ``main_nm``, passive 0 (compliant) or ``assist_nm``."""
    if mode not in ("compliant", "assisted"):
        raise ValueError(f"unknown mode '{mode}'; expected 'compliant' or 'assisted'")
    r = get_robot(robot)
    ub = np.zeros(2)
    ub[r.active] = main_nm
    ub[r.passive] = 0.0 if mode == "compliant" else assist_nm
    return ub
