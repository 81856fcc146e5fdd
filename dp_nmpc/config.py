"""NMPC configuration: horizon, weights, bounds, solver choices; per-robot YAML defaults."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

import yaml

from dp_model.robots import ASSIST_LIMIT_NM, MAIN_TORQUE_LIMIT_NM, get_robot

T = TypeVar("T")


@dataclass(frozen=True)
class NmpcConfig:
    """Tracking OCP of the spec (section "Online NMPC Formulation") and RTI settings.

    Weights are diagonals; ``R`` is (shoulder, elbow).  ``slew_rate_nm_s`` limits u0 around the
    previous command (pendubot in the spec: [20, 100] N m/s; empty = no limit).
    """

    robot: str = "pendubot"
    mode: str = "compliant"
    horizon: int = 18                      # N_MPC nodes
    node_dt_s: float = 0.02                # prediction grid, = reference grid
    reference_timing: str = "interpolate"  # or "floor" (spec: reference index floor(t / dt))
    model_coulomb_eps_rad_s: float = 0.05  # Coulomb smoothing of the prediction model only
    shooting: str = "single"               # "single": re-simulate each preparation (no gaps)
    rk4_substeps: int = 8                  # RK4 steps per node, at least (stiffer models get more)
    control_period_s: float = 0.0025       # expected update period (400 Hz)
    Q: list[float] = field(default_factory=lambda: [120.0, 50.0, 2.0, 2.0])
    Qf: list[float] = field(default_factory=lambda: [3000.0, 1200.0, 80.0, 80.0])
    R: list[float] = field(default_factory=lambda: [0.05, 0.1])
    terminal_cost_hold: str = "lqr"       # "lqr": DARE cost-to-go at upright once the horizon
                                           # ends in the reference's hold; "diagonal": Qf always
    slack_Z: float = 1e5                   # quadratic slack weight
    slack_z: float = 1e3                   # linear slack weight
    soft_rows: int = 6                     # node velocities kept as soft rows (2N = all)
    velocity_max_rad_s: float = 20.0       # soft bound on |dq| at nodes 1..N
    main_torque_limit_nm: float = MAIN_TORQUE_LIMIT_NM
    assist_limit_nm: float = ASSIST_LIMIT_NM
    slew_rate_nm_s: list[float] = field(default_factory=list)
    latency_compensation_s: float = 0.0025  # predict the state this far ahead (command latency)
    hold_dither_nm: float = 0.0            # square-wave dither on the driven joint in the hold
    hold_dither_hz: float = 50.0
    qp_solver: str = "daqp"
    codegen: bool = True                   # compile the preparation with the system C compiler
    codegen_flags: list[str] = field(default_factory=lambda: ["-O1", "-fPIC", "-shared"])
    max_consecutive_failures: int = 3      # then the iterate is re-initialised from the reference
    iterate_reset_velocity_rad_s: float = 50.0  # multiple shooting: an iterate node faster than
                                           # this (platform limit) restarts nodes 1..N from the reference

    def __post_init__(self) -> None:
        get_robot(self.robot)
        if self.mode not in ("compliant", "assisted"):
            raise ValueError(f"NmpcConfig.mode: unknown mode '{self.mode}'")
        for name, n in (("Q", 4), ("Qf", 4), ("R", 2)):
            if len(getattr(self, name)) != n:
                raise ValueError(f"NmpcConfig.{name}: expected {n} diagonal entries")
        if self.slew_rate_nm_s and len(self.slew_rate_nm_s) != 2:
            raise ValueError("NmpcConfig.slew_rate_nm_s: expected [] or 2 entries (N m/s)")
        if self.reference_timing not in ("interpolate", "floor"):
            raise ValueError(f"NmpcConfig.reference_timing: unknown '{self.reference_timing}'")
        if self.terminal_cost_hold not in ("lqr", "lqr_always", "diagonal"):
            raise ValueError(f"NmpcConfig.terminal_cost_hold: unknown '{self.terminal_cost_hold}'")
        if self.shooting not in ("single", "multiple"):
            raise ValueError(f"NmpcConfig.shooting: unknown '{self.shooting}'")
        if self.horizon < 2:
            raise ValueError("NmpcConfig.horizon must be >= 2")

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
    """Per-robot defaults from ``dp_nmpc/config/{robot}.yaml`` (or ``path``), then overrides."""
    p, doc = read_config_file(robot, path)
    values = doc.get("nmpc", doc)
    check_fields(NmpcConfig, values, f"{p}: unknown NMPC config field(s)")
    values = {**values, "robot": robot, "mode": mode, **overrides}
    hints = {f.name: f.type for f in dataclasses.fields(NmpcConfig)}
    for k, v in values.items():  # YAML 1.1 reads "1e5" as a string: coerce by field type
        if hints[k] in ("float", float) and not isinstance(v, bool):
            try:
                values[k] = float(v)
            except (TypeError, ValueError):
                raise ValueError(f"{p}: field '{k}' must be a number, got {v!r}") from None
    return NmpcConfig(**values)
