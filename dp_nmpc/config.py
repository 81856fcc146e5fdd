"""NMPC configuration: horizon, weights, bounds, solver choices; per-robot YAML overrides."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

import yaml

from dp_model.robots import (
    ASSIST_LIMIT_NM,
    CONTROL_PERIOD_S,
    MAIN_TORQUE_LIMIT_NM,
    PLATFORM_TORQUE_LIMIT_NM,
    PLATFORM_VELOCITY_LIMIT_RAD_S,
    ROBOTS,
    get_robot,
)
from dp_model.settings import check_settings, from_mapping, setting

T = TypeVar("T")


@dataclass(frozen=True)
class NmpcConfig:
    """Tracking OCP of the spec (section "Online NMPC Formulation") and RTI settings.

    Weights are diagonals; ``R`` is (shoulder, elbow).  ``slew_rate_nm_s`` limits u0 around the
    previous command (pendubot in the spec: [20, 100] N m/s; empty = no limit).  The defaults
    here are the only ones: ``dp_nmpc/config/{robot}.yaml`` holds each robot's differences.
    """

    robot: str = setting("pendubot", "robot (which joint is driven)", choices=tuple(ROBOTS))
    mode: str = setting("compliant", "compliant (passive torque exactly 0) or assisted",
                        choices=("compliant", "assisted"))
    horizon: int = setting(18, "N_MPC nodes (spec)", min=2)
    node_dt_s: float = setting(0.02, "prediction grid, = reference grid (spec)", unit="s",
                               min=0.0, min_exclusive=True)
    reference_timing: str = setting("interpolate", "reference at the update time, or the spec's "
                                    "floor(t / dt) node", choices=("interpolate", "floor"))
    model_coulomb_eps_rad_s: float = setting(0.05, "Coulomb smoothing of the prediction model "
                                             "only", unit="rad/s", min=0.0, min_exclusive=True)
    shooting: str = setting("single", "single: re-simulate each preparation (no gaps); multiple: "
                            "linearise on the previous iterate", choices=("single", "multiple"))
    rk4_substeps: int = setting(8, "RK4 steps per node, at least (stiffer models get more)", min=1)
    control_period_s: float = setting(CONTROL_PERIOD_S, "expected update period", unit="s",
                                      min=0.0, min_exclusive=True)
    Q: list[float] = setting([120.0, 50.0, 2.0, 2.0], "stage state weight diagonal (spec)",
                             min=0.0, length=4)
    Qf: list[float] = setting([3000.0, 1200.0, 80.0, 80.0], "terminal weight diagonal (spec)",
                              min=0.0, length=4)
    R: list[float] = setting([0.05, 0.1], "torque weight diagonal (shoulder, elbow; spec)",
                             min=0.0, length=2)
    terminal_cost_hold: str = setting("lqr", "lqr: DARE cost-to-go at upright once the horizon "
                                      "ends in the reference's hold; lqr_always; tvlqr: a "
                                      "time-varying LQR's cost-to-go along the reference where the "
                                      "horizon ends; diagonal: Qf always",
                                      choices=("lqr", "lqr_always", "tvlqr", "diagonal"))
    slack_Z: float = setting(1e5, "quadratic slack weight (spec)", min=0.0)
    slack_z: float = setting(1e3, "linear slack weight (spec)", min=0.0)
    soft_rows: int = setting(6, "node velocities kept as soft rows (2N = all)", min=0)
    velocity_max_rad_s: float = setting(20.0, "soft bound on |dq| at nodes 1..N (spec)",
                                        unit="rad/s", min=0.0, min_exclusive=True)
    main_torque_limit_nm: float = setting(MAIN_TORQUE_LIMIT_NM, "driven-joint torque bound (spec)",
                                          unit="N m", min=0.0, max=PLATFORM_TORQUE_LIMIT_NM)
    assist_limit_nm: float = setting(ASSIST_LIMIT_NM, "passive-joint bound in assisted mode",
                                     unit="N m", min=0.0, max=ASSIST_LIMIT_NM)
    slew_rate_nm_s: list[float] = setting([], "limit of u0 around the previous command "
                                          "(shoulder, elbow; [] = none)", unit="N m/s", min=0.0,
                                          length=(0, 2))
    latency_compensation_s: float = setting(CONTROL_PERIOD_S, "predict the state this far ahead "
                                            "(command latency)", unit="s", min=0.0)
    stall_hedge_s: float = setting(0.0, "in a burst of platform stalls, send the plan's torque "
                                   "averaged over a hold this long (as a held torque moves the "
                                   "position), not its first: the torque may be held through the "
                                   "next stall (decision 0056; 0: off)", unit="s", min=0.0)
    stall_gap_s: float = setting(0.02, "a sample step longer than this is a stall and starts a "
                                 "burst", unit="s", min=0.0, min_exclusive=True)
    stall_burst_s: float = setting(0.4, "a burst lasts this long after its last stall", unit="s",
                                   min=0.0)
    hold_dither_nm: float = setting(0.0, "square-wave dither on the driven joint in the hold",
                                    unit="N m", min=0.0)
    hold_dither_hz: float = setting(50.0, "dither frequency", unit="Hz", min=0.0, min_exclusive=True)
    qp_solver: str = setting("daqp", "casadi.conic plugin of the QP")
    codegen: bool = setting(True, "compile the preparation with the system C compiler")
    codegen_flags: list[str] = setting(["-O1", "-fPIC", "-shared"], "C compiler flags")
    max_consecutive_failures: int = setting(3, "then the iterate is re-initialised from the "
                                            "reference", min=1)
    iterate_reset_velocity_rad_s: float = setting(
        PLATFORM_VELOCITY_LIMIT_RAD_S, "multiple shooting: an iterate node faster than this "
        "restarts nodes 1..N from the reference", unit="rad/s", min=0.0, min_exclusive=True)

    def __post_init__(self) -> None:
        check_settings(self)

    @property
    def active_joints(self) -> list[int]:
        """Indices of the torques that are QP variables (compliant: the driven joint only)."""
        r = get_robot(self.robot)
        return [r.active] if self.mode == "compliant" else [0, 1]

    def torque_upper(self) -> list[float]:
        r = get_robot(self.robot)
        ub = [0.0, 0.0]
        ub[r.active] = self.main_torque_limit_nm
        ub[r.passive] = 0.0 if self.mode == "compliant" else self.assist_limit_nm
        return ub


def config_path(robot: str) -> Path:
    return Path(str(resources.files("dp_nmpc") / "config" / f"{robot}.yaml"))


def read_config_file(robot: str, path: str | Path | None = None) -> tuple[Path, dict[str, Any]]:
    """(path, parsed document) of ``dp_nmpc/config/{robot}.yaml`` or ``path``; its sections are
    ``nmpc:`` (``load_config``) and ``recovery:`` (``recovery.load_recovery_config``)."""
    p = Path(path) if path else config_path(robot)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: NMPC config file not found")
    return p, yaml.safe_load(p.read_text()) or {}


def check_fields(cls: type, values: dict[str, Any], message: str) -> None:
    """ValueError ``"{message} [names]"`` if ``values`` has keys that are not fields of ``cls``."""
    unknown = sorted(set(values) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
        raise ValueError(f"{message} {unknown}")


def load_section(robot: str, section: str, factory: Callable[[dict[str, Any]], T],
                 path: str | Path | None = None, **overrides: Any) -> T:
    """``factory(values)`` of one section of the robot file (then ``overrides``); a bad value
    raises ValueError naming the file and the section."""
    p, doc = read_config_file(robot, path)
    values = dict(doc.get(section) or {})
    values.update(overrides)
    try:
        return factory(values)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{p}: {section}: {e}") from e


def load_config(robot: str, mode: str = "compliant", path: str | Path | None = None,
                **overrides: Any) -> NmpcConfig:
    """``NmpcConfig`` defaults, then the robot's ``nmpc:`` section of ``dp_nmpc/config/{robot}.yaml``
    (or ``path``), then ``overrides``; a bad key or value raises ValueError naming the file."""
    p, doc = read_config_file(robot, path)
    values = doc.get("nmpc", doc)
    check_fields(NmpcConfig, values, f"{p}: unknown NMPC config field(s)")
    return from_mapping(NmpcConfig, {**values, "robot": robot, "mode": mode}, str(p), **overrides)
