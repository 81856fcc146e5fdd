"""The 12 base parameters of the spec's model, their YAML files and their fingerprint."""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import yaml

#: Smoothing velocity of the Coulomb term, rad/s (fixed by the spec).
EPS_RAD_S = 0.05
#: Velocity scale of the sqrt-drag term, rad/s (fixed by the spec).
V0_RAD_S = 0.5

#: Order of the 12 parameters in every vector form (solver parameter vectors, fits, hashes).
PARAM_NAMES: tuple[str, ...] = (
    "P1", "P2", "P3", "P4", "P5", "P6", "b1", "b2", "cf1", "cf2", "d1", "d2",
)

PARAM_UNITS: dict[str, str] = {
    "P1": "kg m^2", "P2": "kg m^2", "P3": "kg m^2", "P6": "kg m^2",
    "P4": "N m", "P5": "N m", "cf1": "N m", "cf2": "N m",
    "b1": "N m s/rad", "b2": "N m s/rad", "d1": "N m s^2/rad^2", "d2": "N m s^2/rad^2",
}

_FRICTION = ("b1", "b2", "cf1", "cf2", "d1", "d2")

#: How far an unseen cell's parameters may lie from a prior model, as the quick fits' Gaussian
#: prior: SD = relative SD x the prior's value (inertia and gravity terms, friction, sqrt-drag) ...
PRIOR_REL_SD: dict[str, float] = {**{f"P{i}": 0.3 for i in range(1, 7)},
                                  "b1": 1.0, "b2": 1.0, "cf1": 1.0, "cf2": 1.0, "d1": 0.01, "d2": 0.01}
#: ... and at least this, in the parameter's unit (N m s/rad): the cells' viscous terms range
#: over 1e-6-3e-4, so a relative SD around a prior near zero would pin it there (decision 0037).
PRIOR_SD_FLOOR: dict[str, float] = {"b1": 2e-4, "b2": 2e-4}


class ParamsError(ValueError):
    """A parameter file or value is missing, unknown, non-finite or physically impossible."""


@dataclass(frozen=True)
class BaseParams:
    """Base parameters of the double pendulum, SI units (see ``PARAM_UNITS``).

    M11 = P1 + 2 P2 cos q2, M12 = P3 + P2 cos q2, M22 = P6,
    G1 = P4 sin q1 + P5 sin(q1 + q2), G2 = P5 sin(q1 + q2);
    friction per joint b dq + cf tanh(dq / eps) + d dq sqrt(dq^2 + v0^2).
    ``provenance`` is free-form metadata (cell, bags, fit statistics); it is not hashed.
    """

    P1: float
    P2: float
    P3: float
    P4: float
    P5: float
    P6: float
    b1: float = 0.0
    b2: float = 0.0
    cf1: float = 0.0
    cf2: float = 0.0
    d1: float = 0.0
    d2: float = 0.0
    provenance: dict[str, Any] = field(default_factory=dict, compare=False, hash=False)

    def __post_init__(self) -> None:
        validate_values({n: getattr(self, n) for n in PARAM_NAMES})

    def to_vector(self) -> np.ndarray:
        """The 12 values in ``PARAM_NAMES`` order, shape (12,)."""
        return np.array([getattr(self, n) for n in PARAM_NAMES], dtype=float)

    @classmethod
    def from_vector(cls, p: Any, provenance: dict[str, Any] | None = None) -> BaseParams:
        v = np.asarray(p, dtype=float).reshape(-1)
        if v.size != len(PARAM_NAMES):
            raise ParamsError(f"expected {len(PARAM_NAMES)} parameter values, got {v.size}")
        return cls(**{n: float(x) for n, x in zip(PARAM_NAMES, v, strict=True)},
                   provenance=dict(provenance or {}))

    def values(self) -> dict[str, float]:
        return {n: float(getattr(self, n)) for n in PARAM_NAMES}

    def sha256(self) -> str:
        """Fingerprint of the 12 values, stable across YAML save/load (repr round-trips floats)."""
        text = json.dumps({n: repr(float(getattr(self, n))) for n in PARAM_NAMES}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()

    def scaled(self, **factors: float) -> BaseParams:
        """A copy with some values multiplied, e.g. ``scaled(P1=1.05)``."""
        return replace(self, **{k: getattr(self, k) * f for k, f in factors.items()})

    def mass_matrix(self, q2: float) -> np.ndarray:
        c = math.cos(q2)
        m12 = self.P3 + self.P2 * c
        return np.array([[self.P1 + 2 * self.P2 * c, m12], [m12, self.P6]])

    def min_inertia(self) -> float:
        """Smallest eigenvalue of the mass matrix over all elbow angles, kg m^2.  M is affine in
        cos(q2), so its smallest eigenvalue is concave in it: the minimum is at q2 = 0 or pi."""
        return float(min(np.linalg.eigvalsh(self.mass_matrix(q2))[0] for q2 in (0.0, math.pi)))


def validate_values(values: dict[str, Any], source: str = "parameters") -> dict[str, float]:
    """Check names, finiteness and physical sense; return floats. Errors name ``source`` and field."""
    unknown = sorted(str(k) for k in set(values) - set(PARAM_NAMES))
    if unknown:
        raise ParamsError(f"{source}: unknown parameter field(s) {unknown}; expected {PARAM_NAMES}")
    missing = [n for n in PARAM_NAMES if n not in values]
    if missing:
        raise ParamsError(f"{source}: missing parameter field(s) {missing}")
    out: dict[str, float] = {}
    for n in PARAM_NAMES:
        try:
            v = float(values[n])
        except (TypeError, ValueError):
            raise ParamsError(f"{source}: field '{n}' is not a number: {values[n]!r}") from None
        if not math.isfinite(v):
            raise ParamsError(f"{source}: field '{n}' is not finite: {v}")
        out[n] = v
    for n in _FRICTION:
        if out[n] < 0:
            raise ParamsError(f"{source}: field '{n}' is negative ({out[n]}); friction must be >= 0")
    for n in ("P1", "P6"):
        if out[n] <= 0:
            raise ParamsError(f"{source}: field '{n}' must be a positive inertia, got {out[n]}")
    if out["P4"] <= 0 or out["P5"] <= 0:
        bad = "P4" if out["P4"] <= 0 else "P5"
        raise ParamsError(f"{source}: field '{bad}' must be a positive gravity term, got {out[bad]}")
    # det M(q2) is concave in cos q2, so positive definiteness at cos q2 = +-1 covers all q2.
    for c in (-1.0, 1.0):
        m11 = out["P1"] + 2 * out["P2"] * c
        m12 = out["P3"] + out["P2"] * c
        if m11 <= 0 or m11 * out["P6"] - m12**2 <= 0:
            raise ParamsError(
                f"{source}: fields 'P1', 'P2', 'P3', 'P6' give a mass matrix that is not positive "
                f"definite at cos(q2) = {c:+.0f} (M11 = {m11:.3e}, det = "
                f"{m11 * out['P6'] - m12**2:.3e})")
    return out


def load_params(path: str | Path) -> BaseParams:
    """Read a parameter YAML (``parameters:`` mapping plus optional ``provenance:``)."""
    path = Path(path)
    if not path.is_file():
        raise ParamsError(f"{path}: parameter file not found")
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise ParamsError(f"{path}: not valid YAML: {e}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("parameters"), dict):
        raise ParamsError(f"{path}: field 'parameters' (a mapping of the 12 values) is missing")
    values = validate_values(doc["parameters"], str(path))
    fixed = doc.get("fixed") or {}
    if not isinstance(fixed, dict):
        raise ParamsError(f"{path}: field 'fixed' must be a mapping (eps, v0), got {fixed!r}")
    for name, expected in (("eps", EPS_RAD_S), ("v0", V0_RAD_S)):
        if name not in fixed:
            continue
        try:
            same = math.isclose(float(fixed[name]), expected)
        except (TypeError, ValueError):
            same = False
        if not same:
            raise ParamsError(f"{path}: field 'fixed.{name}' = {fixed[name]!r} but the model fixes "
                              f"{name} = {expected}")
    provenance = doc.get("provenance") or {}
    if not isinstance(provenance, dict):
        raise ParamsError(f"{path}: field 'provenance' must be a mapping, got {type(provenance).__name__}")
    params = BaseParams(**values, provenance=dict(provenance))
    stored = doc.get("sha256")
    if stored is not None and str(stored) != params.sha256():
        raise ParamsError(f"{path}: field 'sha256' ({str(stored)[:12]}...) does not match the values "
                          f"({params.sha256()[:12]}...): the file was edited by hand?")
    return params


def save_params(path: str | Path, params: BaseParams, provenance: dict[str, Any] | None = None
                ) -> Path:
    """Write ``params`` as YAML with units, fixed constants, provenance and sha256."""
    path = Path(path)
    prov = dict(params.provenance)
    prov.update(provenance or {})
    doc = {
        "parameters": {n: float(getattr(params, n)) for n in PARAM_NAMES},
        "units": dict(PARAM_UNITS),
        "fixed": {"eps": EPS_RAD_S, "v0": V0_RAD_S},
        "sha256": params.sha256(),
        "provenance": plain(prov),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def plain(obj: Any) -> Any:
    """NumPy scalars/arrays and paths inside nested provenance -> YAML/JSON-safe Python types."""
    if isinstance(obj, dict):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    return obj


def shipped_params_path(name: str = "cell203") -> Path:
    """Path of a parameter file shipped in ``dp_model/params`` (e.g. ``cell203``)."""
    return Path(str(resources.files("dp_model") / "params" / f"{name}.yaml"))


def load_shipped(name: str = "cell203") -> BaseParams:
    return load_params(shipped_params_path(name))


def as_param_vector(p: Any) -> Any:
    """BaseParams -> (12,) array; arrays and CasADi symbols pass through."""
    if isinstance(p, BaseParams):
        return p.to_vector()
    return p


__all__ = [
    "BaseParams", "ParamsError", "PARAM_NAMES", "PARAM_UNITS", "EPS_RAD_S", "V0_RAD_S",
    "PRIOR_REL_SD", "PRIOR_SD_FLOOR",
    "load_params", "save_params", "validate_values", "shipped_params_path", "load_shipped",
    "as_param_vector",
]
