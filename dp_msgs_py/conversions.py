"""NumPy <-> message conversions. Needs the message packages, not rclpy itself.

Joint order is always (shoulder, elbow); angles in rad, velocities in rad/s, torques in N m.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
from builtin_interfaces.msg import Duration, Time
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from .topics import JOINT_NAMES

# ---------------------------------------------------------------- time


def seconds_to_time(t: float) -> Time:
    ns = int(round(t * 1e9))
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def time_to_seconds(stamp: Time) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def time_to_ns(stamp: Time) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def ns_to_time(ns: int) -> Time:
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def seconds_to_duration(t: float) -> Duration:
    ns = int(round(t * 1e9))
    return Duration(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def duration_to_seconds(d: Duration) -> float:
    return d.sec + d.nanosec * 1e-9


# ---------------------------------------------------------------- JointState


def arrays_to_joint_state(stamp: Time | float, q: Any = None, dq: Any = None,
                          effort: Any = None) -> JointState:
    """JointState with names (shoulder, elbow); None fields stay empty."""
    msg = JointState()
    msg.header.stamp = stamp if isinstance(stamp, Time) else seconds_to_time(float(stamp))
    msg.name = list(JOINT_NAMES)
    if q is not None:
        msg.position = [float(v) for v in q]
    if dq is not None:
        msg.velocity = [float(v) for v in dq]
    if effort is not None:
        msg.effort = [float(v) for v in effort]
    return msg


def command_to_joint_state(stamp: Time | float, tau: Any) -> JointState:
    """A torque command: effort only."""
    return arrays_to_joint_state(stamp, effort=tau)


def _field(msg: JointState, name: str, values: Any) -> np.ndarray | None:
    if len(values) == 0:
        return None
    a = np.asarray(values, dtype=float)
    if a.shape != (2,):
        raise ValueError(f"JointState.{name} has {a.size} entries, expected 2 (shoulder, elbow)")
    if list(msg.name) and list(msg.name) != list(JOINT_NAMES):
        order = [list(msg.name).index(j) for j in JOINT_NAMES]  # reorder if names are permuted
        a = a[order]
    return a


def joint_state_to_arrays(msg: JointState
                          ) -> tuple[float, np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """(t [s], q (2,) or None, dq (2,) or None, effort (2,) or None), in (shoulder, elbow) order."""
    return (time_to_seconds(msg.header.stamp), _field(msg, "position", msg.position),
            _field(msg, "velocity", msg.velocity), _field(msg, "effort", msg.effort))


# ---------------------------------------------------------------- reference


def reference_to_trajectory(X: np.ndarray, U: np.ndarray, dt: float,
                            stamp: Time | float = 0.0) -> JointTrajectory:
    """Reference X (4, n) and U (2, n-1) -> JointTrajectory with one point per node.

    Point k: positions X[0:2, k], velocities X[2:4, k], effort U[:, k] (empty at the last node),
    time_from_start k * dt.
    """
    X = np.asarray(X, dtype=float)
    U = np.asarray(U, dtype=float)
    if X.ndim != 2 or X.shape[0] != 4 or U.shape != (2, X.shape[1] - 1):
        raise ValueError(f"reference shapes X {X.shape}, U {U.shape}: expected (4, n), (2, n-1)")
    msg = JointTrajectory()
    msg.header.stamp = stamp if isinstance(stamp, Time) else seconds_to_time(float(stamp))
    msg.joint_names = list(JOINT_NAMES)
    n = X.shape[1]
    for k in range(n):
        pt = JointTrajectoryPoint()
        pt.positions = X[0:2, k].tolist()
        pt.velocities = X[2:4, k].tolist()
        if k < n - 1:
            pt.effort = U[:, k].tolist()
        pt.time_from_start = seconds_to_duration(k * dt)
        msg.points.append(pt)
    return msg


def trajectory_to_reference(msg: JointTrajectory) -> tuple[np.ndarray, np.ndarray, float]:
    """Inverse of ``reference_to_trajectory``: (X (4, n), U (2, n-1), dt [s])."""
    if list(msg.joint_names) != list(JOINT_NAMES):
        raise ValueError(f"reference joint_names {list(msg.joint_names)}, expected {JOINT_NAMES}")
    n = len(msg.points)
    if n < 2:
        raise ValueError(f"reference has {n} points, need at least 2")
    X = np.empty((4, n))
    U = np.empty((2, n - 1))
    for k, pt in enumerate(msg.points):
        X[0:2, k] = pt.positions
        X[2:4, k] = pt.velocities
        if k < n - 1:
            U[:, k] = pt.effort
    t = np.array([duration_to_seconds(p.time_from_start) for p in msg.points])
    dt = float(np.round((t[-1] - t[0]) / (n - 1), 9))
    return X, U, dt


# ---------------------------------------------------------------- diagnostics

#: Layout of /nmpc/diagnostics (Float64MultiArray); also written into layout.dim[0].label.
DIAGNOSTICS_FIELDS: tuple[str, ...] = (
    "state_stamp_s", "solve_time_s", "feedback_time_s", "preparation_time_s", "status",
    "qp_iterations", "ref_index", "cost", "tau1_nm", "tau2_nm", "mode",
)


def diagnostics_to_msg(values: dict[str, float]) -> Float64MultiArray:
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=",".join(DIAGNOSTICS_FIELDS),
                                          size=len(DIAGNOSTICS_FIELDS),
                                          stride=len(DIAGNOSTICS_FIELDS))]
    msg.data = [float(values.get(k, float("nan"))) for k in DIAGNOSTICS_FIELDS]
    return msg


def msg_to_diagnostics(msg: Float64MultiArray) -> dict[str, float]:
    labels = msg.layout.dim[0].label.split(",") if msg.layout.dim else list(DIAGNOSTICS_FIELDS)
    return dict(zip(labels, msg.data, strict=False))


# ---------------------------------------------------------------- JSON strings


def json_msg(obj: dict[str, Any]) -> String:
    return String(data=json.dumps(obj, sort_keys=True, default=json_default))


def msg_json(msg: String) -> dict[str, Any]:
    return json.loads(msg.data)


def json_default(o: Any) -> Any:
    """``json.dumps(default=...)`` for NumPy arrays and scalars."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
