"""Message conventions of the graph: topics, QoS, joint names, NumPy conversions."""

from . import topics
from .conversions import (
    DIAGNOSTICS_FIELDS,
    arrays_to_joint_state,
    command_to_joint_state,
    diagnostics_to_msg,
    joint_state_to_arrays,
    json_msg,
    msg_json,
    msg_to_diagnostics,
    ns_to_time,
    reference_to_trajectory,
    seconds_to_time,
    time_to_ns,
    time_to_seconds,
    trajectory_to_reference,
)
from .topics import JOINT_NAMES

__all__ = [
    "topics", "JOINT_NAMES", "DIAGNOSTICS_FIELDS", "arrays_to_joint_state",
    "command_to_joint_state", "diagnostics_to_msg", "joint_state_to_arrays", "json_msg",
    "msg_json", "msg_to_diagnostics", "ns_to_time", "reference_to_trajectory",
    "seconds_to_time", "time_to_ns", "time_to_seconds", "trajectory_to_reference",
]
