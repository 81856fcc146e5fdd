"""Configuration dataclasses of dp_sysid, with defaults in ``dp_sysid/config/*.yaml``."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from .objective import LinkLengthPrior
from .trajectory import SysidError


@dataclass(frozen=True)
class FitConfig:
    """Settings of the re-anchored window fit (see config/fit.yaml for the meaning of each)."""

    window_steps: int = 80
    free_anchors: bool = False
    anchor_iterations: int = 2
    min_tail_steps: int = 10
    max_substep_s: float = 0.0025
    velocity_lag_s: float = 0.003
    rest_velocity_rad_s: float = 0.5
    angle_scale_deg: float = 1.0
    velocity_scale_rad_s: float = 1.0
    refine_window_steps: int = 100000
    refine_velocity_scale_rad_s: float = math.inf
    refine_max_iter: int = 30
    refine_weighting: str = "trajectory"
    refine_objective: str = "mse"
    refine_rounds: int = 3
    refine_max_substep_s: float = 0.0025
    refine_solvers: tuple[str, ...] = ("ipopt", "trf")
    solver: str = "ipopt"
    fallback: bool = True
    max_iter: int = 100
    tol: float = 1e-8
    ftol_rel: float = 1e-6
    lower_factor: float = 0.2
    upper_factor: float = 5.0
    friction_upper: tuple[float, ...] = (5e-3, 5e-3, 2e-2, 2e-2, 1e-4, 1e-4)
    starts: int = 1
    start_spread: float = 0.2
    seed: int = 0
    select: str = "train_rollout"
    weak_vif: float = 50.0
    link1_length_m: float | None = None
    link1_length_sd_m: float = 0.0005
    print_level: int = 5

    def __post_init__(self) -> None:
        if self.anchor_iterations < 1:
            raise SysidError("fit config: field 'anchor_iterations' must be >= 1, "
                             f"got {self.anchor_iterations}")
        if self.window_steps < 1 or self.min_tail_steps < 1:
            raise SysidError("fit config: field 'window_steps' and 'min_tail_steps' must be >= 1")
        if self.max_substep_s < 0 or self.refine_window_steps < 0 or self.velocity_lag_s < 0:
            raise SysidError("fit config: fields 'max_substep_s', 'refine_window_steps' and "
                             "'velocity_lag_s' must be >= 0")
        if self.select not in ("train_rollout", "cost"):
            raise SysidError(f"fit config: field 'select' is {self.select!r}, expected train_rollout or cost")
        if self.refine_weighting not in ("sample", "trajectory"):
            raise SysidError(f"fit config: field 'refine_weighting' is {self.refine_weighting!r}, "
                             "expected sample or trajectory")
        if self.refine_objective not in ("mse", "rmse"):
            raise SysidError(f"fit config: field 'refine_objective' is {self.refine_objective!r}, "
                             "expected mse or rmse")
        if self.solver not in ("ipopt", "trf"):
            raise SysidError(f"fit config: field 'solver' is {self.solver!r}, expected ipopt or trf")
        if not self.refine_solvers or any(v not in ("ipopt", "trf") for v in self.refine_solvers):
            raise SysidError(f"fit config: field 'refine_solvers' is {list(self.refine_solvers)!r}, "
                             "expected a non-empty list of ipopt and/or trf")
        if len(self.friction_upper) != 6:
            raise SysidError("fit config: field 'friction_upper' needs 6 values (b1 b2 cf1 cf2 d1 d2)")
        if not 0 < self.lower_factor < 1 < self.upper_factor:
            raise SysidError("fit config: need 0 < lower_factor < 1 < upper_factor")
        self.link1_prior()                                             # checks the values

    def link1_prior(self) -> LinkLengthPrior | None:
        """The ``LinkLengthPrior`` of this config, or None (``link1_length_m`` null)."""
        if self.link1_length_m is None:
            return None
        return LinkLengthPrior(float(self.link1_length_m), float(self.link1_length_sd_m))

    def with_overrides(self, **kw: Any) -> FitConfig:
        return replace(self, **{k: v for k, v in kw.items() if v is not None})


def load_fit_config(path: str | Path | None = None, **overrides: Any) -> FitConfig:
    """FitConfig from ``path`` (default: the shipped config/fit.yaml) plus overrides."""
    src = Path(path) if path else Path(str(resources.files("dp_sysid") / "config" / "fit.yaml"))
    try:
        doc = yaml.safe_load(src.read_text()) or {}
    except (OSError, yaml.YAMLError) as e:
        raise SysidError(f"{src}: cannot read fit config: {e}") from None
    names = {f.name for f in fields(FitConfig)}
    unknown = sorted(set(doc) - names)
    if unknown:
        raise SysidError(f"{src}: unknown fit config field(s) {unknown}")
    for key in ("velocity_scale_rad_s", "refine_velocity_scale_rad_s"):
        if isinstance(doc.get(key), str) and doc[key].strip().lower() in ("inf", ".inf"):
            doc[key] = math.inf
    if isinstance(doc.get("refine_solvers"), str):
        doc["refine_solvers"] = [doc["refine_solvers"]]
    if "refine_solvers" in doc:
        doc["refine_solvers"] = tuple(str(v) for v in doc["refine_solvers"])
    if "friction_upper" in doc:
        doc["friction_upper"] = tuple(float(v) for v in doc["friction_upper"])
    return FitConfig(**doc).with_overrides(**overrides)
