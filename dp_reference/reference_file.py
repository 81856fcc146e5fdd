"""The reference file format: one ``.npz`` per swing-up reference, with provenance.

Arrays (``allow_pickle=False``): ``X`` (4, n) states [q1, q2, dq1, dq2] (rad, rad/s) at the
nodes, ``U`` (2, n-1) torques [tau1, tau2] (N m) held over each node interval, ``dt`` (s, scalar),
``robot`` and ``mode`` (strings), ``params_sha256`` (``BaseParams.sha256()`` of the model the
reference was computed with), ``format_version`` (int) and ``meta`` (a JSON string: duration,
hold, bounds, weights, IPOPT statistics, integral of tau^2 dt, peak |dq|, T search, ...).
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from dp_model import ROBOTS, BaseParams
from dp_model.params import plain

FORMAT_VERSION = 1
MODES: tuple[str, ...] = ("compliant", "assisted")
#: Slack on the stored torque bounds when validating (IPOPT's bound relaxation is ~1e-8 relative).
BOUND_TOL_NM = 1e-7
_SHA = re.compile(r"^[0-9a-f]{64}$")


class ReferenceFileError(ValueError):
    """A reference file is missing, malformed, or does not belong to the given model/robot/mode.

    (Not called ``ReferenceError``: that name is a Python builtin.)
    """


@dataclass
class Reference:
    """A swing-up reference: nodes ``X`` (4, n), torques ``U`` (2, n-1), node spacing ``dt`` s.

    ``meta`` holds the provenance (see module docstring); ``path`` is where it was loaded from.
    """

    X: np.ndarray
    U: np.ndarray
    dt: float
    robot: str
    mode: str
    params_sha256: str
    meta: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None

    @property
    def nodes(self) -> int:
        return int(self.X.shape[1])

    @property
    def duration_s(self) -> float:
        """Total length including the hold, s."""
        return (self.nodes - 1) * self.dt

    @property
    def swing_up_nodes(self) -> int:
        """Number of swing-up intervals (the hold follows), from ``meta['T']``."""
        return int(round(float(self.meta.get("T", self.duration_s)) / self.dt))

    @property
    def times(self) -> np.ndarray:
        """Node times (n,), s."""
        return np.arange(self.nodes) * self.dt

    def summary(self) -> dict[str, Any]:
        """Short provenance dictionary (what ``/reference/info`` carries)."""
        return {
            "robot": self.robot, "mode": self.mode, "params_sha256": self.params_sha256,
            "dt": self.dt, "T": float(self.meta.get("T", self.duration_s)),
            "hold_s": float(self.meta.get("hold_s", 0.0)), "nodes": self.nodes,
            "file": str(self.path) if self.path is not None else None,
        }

    def save(self, path: str | Path) -> Path:
        """Write the ``.npz`` (validated first); returns the path."""
        path = Path(path)
        validate(self, str(path))
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("wb") as fh:
            np.savez(fh, X=np.asarray(self.X, dtype=float), U=np.asarray(self.U, dtype=float),
                     dt=np.float64(self.dt), robot=np.str_(self.robot), mode=np.str_(self.mode),
                     params_sha256=np.str_(self.params_sha256),
                     format_version=np.int64(FORMAT_VERSION),
                     meta=np.str_(json.dumps(plain(self.meta), sort_keys=True)))
        self.path = path
        return path

    @classmethod
    def load(cls, path: str | Path, params: BaseParams | None = None, robot: str | None = None,
             mode: str | None = None) -> Reference:
        return load_reference(path, params=params, robot=robot, mode=mode)


def validate(ref: Reference, source: str = "reference") -> None:
    """Check shapes, finiteness, dt, robot/mode names, sha256 form and the stored torque bounds.

    Raises ``ReferenceFileError`` naming ``source`` and the field.
    """
    X = np.asarray(ref.X)
    U = np.asarray(ref.U)
    if X.ndim != 2 or X.shape[0] != 4 or X.shape[1] < 2:
        raise ReferenceFileError(f"{source}: field 'X' has shape {X.shape}, expected (4, n) with n >= 2")
    if U.shape != (2, X.shape[1] - 1):
        raise ReferenceFileError(f"{source}: field 'U' has shape {U.shape}, expected (2, {X.shape[1] - 1})")
    for name, a in (("X", X), ("U", U)):
        if not np.all(np.isfinite(a)):
            raise ReferenceFileError(f"{source}: field '{name}' contains non-finite values")
    if not (isinstance(ref.dt, float | int) and math.isfinite(ref.dt) and ref.dt > 0):
        raise ReferenceFileError(f"{source}: field 'dt' = {ref.dt!r} is not a positive number of seconds")
    if ref.robot not in ROBOTS:
        raise ReferenceFileError(f"{source}: field 'robot' = {ref.robot!r}, expected one of {sorted(ROBOTS)}")
    if ref.mode not in MODES:
        raise ReferenceFileError(f"{source}: field 'mode' = {ref.mode!r}, expected one of {MODES}")
    if not isinstance(ref.params_sha256, str) or not _SHA.match(ref.params_sha256):
        raise ReferenceFileError(f"{source}: field 'params_sha256' = {ref.params_sha256!r} is not a sha256")
    bounds = ref.meta.get("torque_bounds_nm")
    if bounds is not None:
        b = np.asarray(bounds, dtype=float).reshape(-1)
        if b.shape != (2,):
            raise ReferenceFileError(f"{source}: field 'meta.torque_bounds_nm' must have 2 entries")
        over = np.abs(U).max(axis=1) - b
        if np.any(over > BOUND_TOL_NM):
            j = int(np.argmax(over))
            raise ReferenceFileError(f"{source}: field 'U' exceeds 'meta.torque_bounds_nm' on joint {j} "
                                     f"({np.abs(U[j]).max():.6g} > {b[j]:.6g} N m)")
    if ref.mode == "compliant":
        passive = ROBOTS[ref.robot].passive
        if np.any(U[passive] != 0.0):
            raise ReferenceFileError(f"{source}: field 'U' has nonzero passive-joint torque (joint "
                                     f"{passive}) in a compliant reference "
                                     f"(max {np.abs(U[passive]).max():.3g} N m)")


def load_reference(path: str | Path, params: BaseParams | None = None, robot: str | None = None,
                   mode: str | None = None) -> Reference:
    """Read and validate a reference ``.npz``.

    With ``params``, its ``sha256()`` must equal the file's ``params_sha256``; with ``robot`` /
    ``mode``, those must match too. Any problem raises ``ReferenceFileError`` (a ``ValueError``)
    naming the file and the field.
    """
    path = Path(path)
    if not path.is_file():
        raise ReferenceFileError(f"{path}: reference file not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - any unreadable file is a format error
        raise ReferenceFileError(f"{path}: not a readable .npz reference ({e})") from None
    for name in ("X", "U", "dt", "robot", "mode", "params_sha256"):
        if name not in data:
            raise ReferenceFileError(f"{path}: field '{name}' is missing")
    version = int(data["format_version"]) if "format_version" in data else FORMAT_VERSION
    if version != FORMAT_VERSION:
        raise ReferenceFileError(f"{path}: field 'format_version' = {version}, expected {FORMAT_VERSION}")
    if np.asarray(data["dt"]).size != 1:
        raise ReferenceFileError(f"{path}: field 'dt' must be a scalar")
    try:
        meta = json.loads(str(data["meta"])) if "meta" in data else {}
    except json.JSONDecodeError as e:
        raise ReferenceFileError(f"{path}: field 'meta' is not valid JSON ({e})") from None
    ref = Reference(X=np.asarray(data["X"], dtype=float), U=np.asarray(data["U"], dtype=float),
                    dt=float(data["dt"]), robot=str(data["robot"]), mode=str(data["mode"]),
                    params_sha256=str(data["params_sha256"]), meta=meta, path=path)
    validate(ref, str(path))
    if robot is not None and ref.robot != robot:
        raise ReferenceFileError(f"{path}: field 'robot' is {ref.robot!r}, but {robot!r} was requested")
    if mode is not None and ref.mode != mode:
        raise ReferenceFileError(f"{path}: field 'mode' is {ref.mode!r}, but {mode!r} was requested")
    if params is not None and params.sha256() != ref.params_sha256:
        raise ReferenceFileError(
            f"{path}: field 'params_sha256' ({ref.params_sha256[:12]}...) does not match the given "
            f"parameters ({params.sha256()[:12]}...): the reference was computed for another model")
    return ref


def shipped_reference_path(robot: str, mode: str = "compliant", cell: str = "cell203") -> Path:
    """Path of a reference shipped in ``dp_reference/references`` (may not exist yet)."""
    if robot not in ROBOTS:
        raise ReferenceFileError(f"unknown robot {robot!r}; expected one of {sorted(ROBOTS)}")
    if mode not in MODES:
        raise ReferenceFileError(f"unknown mode {mode!r}; expected one of {MODES}")
    return Path(str(resources.files("dp_reference") / "references" / f"{robot}_{mode}_{cell}.npz"))


def load_shipped_reference(robot: str, mode: str = "compliant", params: BaseParams | None = None
                           ) -> Reference:
    return load_reference(shipped_reference_path(robot, mode), params=params, robot=robot, mode=mode)
