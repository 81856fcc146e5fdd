"""Base-parameter double-pendulum model of the spec: parameters, dynamics, RK4 (no ROS)."""

from .dynamics import (
    NP,
    NU,
    NX,
    RK4_STABILITY_LIMIT,
    RK4_STABLE_Z,
    RK4_STABLE_Z_MAX,
    BufferedFunction,
    energy,
    energy_expr,
    friction_stiffness,
    multi_step_function,
    rk4_expr,
    rk4_function,
    rk4_step,
    rollout,
    stable_rk4_step_s,
    stable_rk4_substeps,
    xdot,
    xdot_expr,
    xdot_function,
)
from .params import (
    EPS_RAD_S,
    PARAM_NAMES,
    PARAM_UNITS,
    V0_RAD_S,
    BaseParams,
    ParamsError,
    load_params,
    load_shipped,
    save_params,
    shipped_params_path,
    validate_values,
)
from .robots import ROBOTS, Robot, passive_joint, torque_bounds, wrap_angle, wrap_float

__all__ = [
    "NP", "NU", "NX", "RK4_STABILITY_LIMIT", "RK4_STABLE_Z", "RK4_STABLE_Z_MAX", "BufferedFunction",
    "energy", "energy_expr", "friction_stiffness", "multi_step_function", "stable_rk4_step_s",
    "stable_rk4_substeps",
    "rk4_expr", "rk4_function", "rk4_step", "rollout", "xdot", "xdot_expr", "xdot_function",
    "EPS_RAD_S", "PARAM_NAMES", "PARAM_UNITS", "V0_RAD_S", "BaseParams", "ParamsError",
    "load_params", "load_shipped", "save_params", "shipped_params_path", "validate_values",
    "ROBOTS", "Robot", "passive_joint", "torque_bounds", "wrap_angle", "wrap_float",
]
