"""rosbag2 bags of identification trajectories, read and written with ``rosbags`` (no rclpy).

Topics (ARCHITECTURE.md): ``/joint_states`` sensor_msgs/JointState (header stamp = sample
time, names shoulder/elbow, position q rad, velocity hardware dq rad/s, effort measured
torque if any), ``/command`` sensor_msgs/JointState (effort = commanded [tau1, tau2] N m),
``/sysid/info`` std_msgs/String (JSON: archive, key, label, group, aborted, ...).
The same reader takes bags recorded by ``dp-record`` from the graph.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from dp_msgs_py import topics
from dp_msgs_py.topics import JOINT_NAMES

from .trajectory import SysidError, Trajectory, check_trajectory

SYSID_INFO = "/sysid/info"
JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"
STRING_TYPE = "std_msgs/msg/String"

_TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def _stamp(ns: int) -> Any:
    Time = _TYPESTORE.types["builtin_interfaces/msg/Time"]
    return Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def _joint_state(ns: int, position: Any = (), velocity: Any = (), effort: Any = ()) -> Any:
    JointState = _TYPESTORE.types[JOINT_STATE_TYPE]
    Header = _TYPESTORE.types["std_msgs/msg/Header"]
    return JointState(header=Header(stamp=_stamp(ns), frame_id=""), name=list(JOINT_NAMES),
                      position=np.asarray(position, dtype=np.float64),
                      velocity=np.asarray(velocity, dtype=np.float64),
                      effort=np.asarray(effort, dtype=np.float64))


def write_trajectory(bag_dir: str | Path, traj: Trajectory, storage: str = "mcap",
                     t0_ns: int = 0, effort: np.ndarray | None = None) -> Path:
    """Write ``traj`` as a rosbag2 bag at ``bag_dir`` (must not exist).

    Sample k: /joint_states stamped t0_ns + t[k]; /command (tau[k]) with the same stamp, so the
    command applied during step k is the latest at or before sample k. ``effort`` (N, 2) N m is
    an optional measured torque for /joint_states.
    """
    bag_dir = Path(bag_dir)
    if bag_dir.exists():
        raise SysidError(f"{bag_dir}: output bag already exists")
    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
    stamps = t0_ns + np.round(np.asarray(traj.t, dtype=float) * 1e9).astype(np.int64)
    ser = _TYPESTORE.serialize_cdr
    with Writer(bag_dir, version=9, storage_plugin=plugin) as w:
        c_js = w.add_connection(topics.JOINT_STATES, JOINT_STATE_TYPE, typestore=_TYPESTORE)
        c_cmd = w.add_connection(topics.COMMAND, JOINT_STATE_TYPE, typestore=_TYPESTORE)
        c_info = w.add_connection(SYSID_INFO, STRING_TYPE, typestore=_TYPESTORE)
        info = {k: v for k, v in traj.meta.items() if k != "source"}
        String = _TYPESTORE.types[STRING_TYPE]
        first = int(stamps[0]) if len(stamps) else t0_ns
        w.write(c_info, first, ser(String(data=json.dumps(info, sort_keys=True)), STRING_TYPE))
        for k, ns in enumerate(stamps.tolist()):
            eff = () if effort is None else effort[k]
            w.write(c_js, ns, ser(_joint_state(ns, traj.q[k], traj.dq[k], eff), JOINT_STATE_TYPE))
            w.write(c_cmd, ns, ser(_joint_state(ns, effort=traj.tau[k]), JOINT_STATE_TYPE))
        for key in ("key", "label", "group", "aborted"):
            if key in info:
                w.set_custom_data(f"sysid.{key}", str(info[key]))
    return bag_dir


def _ordered(msg: Any, field: str, topic: str, where: str) -> np.ndarray | None:
    vals = np.asarray(getattr(msg, field), dtype=float)
    if vals.size == 0:
        return None
    names = list(msg.name)
    if names and names != list(JOINT_NAMES):
        try:
            vals = vals[[names.index(j) for j in JOINT_NAMES]]
        except (ValueError, IndexError):
            raise SysidError(f"{where}: topic '{topic}' field 'name' is {names}, expected "
                             f"{list(JOINT_NAMES)}") from None
    if vals.shape != (2,):
        raise SysidError(f"{where}: topic '{topic}' field '{field}' has {vals.size} entries, "
                         "expected 2 (shoulder, elbow)")
    return vals


def read_trajectory(bag_dir: str | Path, min_transitions: int = 1) -> Trajectory:
    """Read one bag into a Trajectory (header stamps as time base, torque matched by time).

    The command applied during step k is the latest /command (header stamp, or log time when
    the stamp is zero) at or before sample k; before the first command the torque is 0.
    Raises SysidError naming the file, topic or field for corrupt bags, missing topics, NaNs
    and trajectories shorter than ``min_transitions`` steps.
    """
    bag_dir = Path(bag_dir)
    where = str(bag_dir)
    if not bag_dir.exists():
        raise SysidError(f"{where}: bag not found")
    samples: list[tuple[int, np.ndarray | None, np.ndarray | None, np.ndarray | None]] = []
    commands: list[tuple[int, np.ndarray]] = []
    info: dict[str, Any] = {}
    try:
        with Reader(bag_dir) as reader:
            conns = {c.topic: c for c in reader.connections}
            for topic in (topics.JOINT_STATES, topics.COMMAND):
                if topic not in conns:
                    raise SysidError(f"{where}: topic '{topic}' is missing (bag has "
                                     f"{sorted(conns)})")
                if conns[topic].msgtype != JOINT_STATE_TYPE:
                    raise SysidError(f"{where}: topic '{topic}' has type {conns[topic].msgtype}, "
                                     f"expected {JOINT_STATE_TYPE}")
            use = [conns[topics.JOINT_STATES], conns[topics.COMMAND]]
            if SYSID_INFO in conns:
                use.append(conns[SYSID_INFO])
            for conn, log_ns, raw in reader.messages(connections=use):
                msg = _TYPESTORE.deserialize_cdr(raw, conn.msgtype)
                if conn.topic == SYSID_INFO:
                    try:
                        info.update(json.loads(msg.data))
                    except json.JSONDecodeError:
                        raise SysidError(f"{where}: topic '{SYSID_INFO}' is not JSON") from None
                    continue
                ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                ns = ns if ns > 0 else log_ns
                if conn.topic == topics.JOINT_STATES:
                    samples.append((ns, _ordered(msg, "position", conn.topic, where),
                                    _ordered(msg, "velocity", conn.topic, where),
                                    _ordered(msg, "effort", conn.topic, where)))
                else:
                    eff = _ordered(msg, "effort", conn.topic, where)
                    if eff is None:
                        raise SysidError(f"{where}: topic '{conn.topic}' message without field "
                                         "'effort'")
                    commands.append((ns, eff))
    except SysidError:
        raise
    except Exception as e:  # rosbags raises many types for corrupt / truncated storage
        raise SysidError(f"{where}: cannot read bag (corrupt or truncated?): "
                         f"{type(e).__name__}: {e}") from None
    if not samples:
        raise SysidError(f"{where}: topic '{topics.JOINT_STATES}' has no messages")
    samples.sort(key=lambda s: s[0])
    for k, s in enumerate(samples):
        for i, fld in ((1, "position"), (2, "velocity")):
            if s[i] is None:
                raise SysidError(f"{where}: topic '{topics.JOINT_STATES}' message {k} has no "
                                 f"field '{fld}'")
    t_ns = np.array([s[0] for s in samples], dtype=np.int64)
    q = np.array([s[1] for s in samples])
    dq = np.array([s[2] for s in samples])
    tau = np.zeros_like(q)
    if commands:
        commands.sort(key=lambda c: c[0])
        c_ns = np.array([c[0] for c in commands], dtype=np.int64)
        c_val = np.array([c[1] for c in commands])
        idx = np.searchsorted(c_ns, t_ns, side="right") - 1
        ok = idx >= 0
        tau[ok] = c_val[idx[ok]]
    for name, arr in (("position", q), ("velocity", dq)):
        bad = ~np.isfinite(arr)
        if bad.any():
            k = int(np.argwhere(bad)[0][0])
            raise SysidError(f"{where}: topic '{topics.JOINT_STATES}' field '{name}' has "
                             f"{int(bad.sum())} NaN/inf value(s), first in message {k}")
    if not np.isfinite(tau).all():
        raise SysidError(f"{where}: topic '{topics.COMMAND}' field 'effort' has NaN/inf values")
    meta = {"name": bag_dir.name, **info, "source": where, "t0_ns": int(t_ns[0])}
    traj = Trajectory(t=(t_ns - t_ns[0]) * 1e-9, q=q, dq=dq, tau=tau, meta=meta)
    abort_t = info.get("abort_t")                # s after the first sample, if the run aborted
    if abort_t is not None:                      # keep the samples up to the abort only
        traj = traj.truncated(int(np.searchsorted(traj.t, float(abort_t), side="right")))
        traj.meta["aborted"] = True
    return check_trajectory(traj, where, min_transitions)


def read_trajectories(bag_dirs: list[str | Path], min_transitions: int = 1) -> list[Trajectory]:
    return [read_trajectory(b, min_transitions) for b in bag_dirs]
