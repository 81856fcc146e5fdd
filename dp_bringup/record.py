"""``dp-record``: record topics of the graph into a rosbag2 bag (``rosbags``, mcap by default).

Raw (serialized) subscriptions write the CDR bytes straight into the bag with the receive time
(wall clock, ns) as log time, as ``ros2 bag record`` does. QoS per topic: best effort (depth
1000) for the control-loop topics and ``/clock`` (a reliable subscriber never hears a best-effort
publisher), reliable + transient-local for the latched ``/reference`` and ``/reference/info``,
reliable (depth 1000) for the rest. Topics whose type is not in ``TOPIC_TYPES`` are subscribed
as soon as the graph shows a publisher (``get_topic_names_and_types``).

The writer is closed on Ctrl-C and SIGTERM (signals only set a flag; the bag is never closed in
the middle of a write), so the bag is readable after any shutdown of the graph. A SIGKILL of the
recorder itself loses the bag's index (rosbags writes metadata.yaml at close).

Usage: ``dp-record [TOPIC ...] -o DIR [--storage mcap|sqlite3] [--meta JSON] [--ros-args ...]``;
no topics = every topic of the graph's table except ``/clock``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import signal
import sys
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from dp_msgs_py import qos, topics
from dp_msgs_py.runtime import isolated_env_defaults, make_executor

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)

#: Message type of each topic of the graph (ARCHITECTURE.md, "Topics").
TOPIC_TYPES: dict[str, str] = {
    topics.JOINT_STATES: "sensor_msgs/msg/JointState",
    topics.STATE: "sensor_msgs/msg/JointState",
    topics.NMPC_COMMAND: "sensor_msgs/msg/JointState",
    topics.COMMAND: "sensor_msgs/msg/JointState",
    topics.REFERENCE: "trajectory_msgs/msg/JointTrajectory",
    topics.REFERENCE_INFO: "std_msgs/msg/String",
    topics.NMPC_DIAGNOSTICS: "std_msgs/msg/Float64MultiArray",
    topics.SAFETY_STATUS: "std_msgs/msg/String",
    topics.CLOCK: "rosgraph_msgs/msg/Clock",
    topics.PLANT_EVENTS: "std_msgs/msg/String",
    topics.CONTROLLER_MODE: "std_msgs/msg/String",
    topics.TORQUE_LIVE: "std_msgs/msg/Bool",
    topics.CONTROLLER_MODEL: "std_msgs/msg/String",
}
#: What ``dp-bringup`` records: everything except /clock (the samples carry the same stamps).
DEFAULT_TOPICS: tuple[str, ...] = tuple(t for t in topics.ALL if t != topics.CLOCK)
LATCHED_TOPICS = (topics.REFERENCE, topics.REFERENCE_INFO, topics.TORQUE_LIVE, topics.CONTROLLER_MODEL)
BEST_EFFORT_TOPICS = (*qos.CONTROL_TOPICS, topics.CLOCK)

_BEST_EFFORT = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                          reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)
_RELIABLE = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                       reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
_LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def message_class(type_name: str) -> type:
    """``'sensor_msgs/msg/JointState'`` -> the rclpy message class."""
    pkg, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


def recording_qos(topic: str) -> QoSProfile:
    if topic in LATCHED_TOPICS:
        return _LATCHED
    if topic in BEST_EFFORT_TOPICS:
        return _BEST_EFFORT
    return _RELIABLE


class Recorder(Node):
    """Node ``recorder``: raw subscriptions -> one rosbag2 bag at ``output`` (must not exist).

    ``counts`` holds messages written per topic; ``close()`` closes the bag (idempotent).
    """

    def __init__(self, output: str | Path, topic_names: Iterable[str] = DEFAULT_TOPICS,
                 storage: str = "mcap", meta: dict[str, Any] | None = None,
                 node_name: str = "recorder", **kw: Any) -> None:
        super().__init__(node_name, **kw)
        self.output = Path(output)
        self.output.parent.mkdir(parents=True, exist_ok=True)
        plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
        self._writer: Writer | None = Writer(self.output, version=9, storage_plugin=plugin)
        self._writer.open()
        if meta:
            self._writer.set_custom_data("dp.run", json.dumps(meta, sort_keys=True, default=str))
        self.counts: dict[str, int] = {}
        self._pending: list[str] = []
        for topic in topic_names:
            if topic in TOPIC_TYPES:
                self._subscribe(topic, TOPIC_TYPES[topic])
            else:
                self._pending.append(topic)
        if self._pending:
            self.create_timer(0.2, self._discover)
        self.get_logger().info(f"recording {sorted(self.counts) + self._pending} into {self.output}")

    def _subscribe(self, topic: str, type_name: str) -> None:
        conn = self._writer.add_connection(topic, type_name, typestore=TYPESTORE)
        self.counts[topic] = 0
        write = self._writer.write
        counts = self.counts
        clock_ns = time.time_ns

        def on_message(data: bytes) -> None:
            if self._writer is not None:
                write(conn, clock_ns(), data)
                counts[topic] += 1

        self.create_subscription(message_class(type_name), topic, on_message, recording_qos(topic),
                                 raw=True)

    def _discover(self) -> None:
        if not self._pending:
            return
        known = dict(self.get_topic_names_and_types())
        for topic in list(self._pending):
            if topic in known and known[topic]:
                self._subscribe(topic, known[topic][0])
                self._pending.remove(topic)
                self.get_logger().info(f"recording {topic} ({known[topic][0]})")

    @property
    def closed(self) -> bool:
        return self._writer is None

    def close(self) -> None:
        """Close the bag (writes the index and metadata.yaml)."""
        if self._writer is not None:
            w, self._writer = self._writer, None
            w.close()
            self.get_logger().info(f"bag closed: {self.output} ({sum(self.counts.values())} messages)")

    def on_shutdown(self) -> None:
        self.close()


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="dp-record", description=__doc__.split("\n\n")[0])
    p.add_argument("topics", nargs="*", help="topics to record (default: the graph's topics but /clock)")
    p.add_argument("-o", "--output", required=True, help="bag directory to create")
    p.add_argument("-a", "--all", action="store_true", help="also record /clock")
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    p.add_argument("--meta", default="", help="JSON object stored as the bag's custom data 'dp.run'")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ros_args = argv[argv.index("--ros-args"):] if "--ros-args" in argv else []
    own = argv[:len(argv) - len(ros_args)]
    a = parse_args(own)
    names = list(a.topics) or list(DEFAULT_TOPICS)
    if a.all and topics.CLOCK not in names:
        names.append(topics.CLOCK)
    stop = {"flag": False}

    def _stop(signum, frame):  # a flag only: never interrupt a write
        stop["flag"] = True

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    isolated_env_defaults()
    rclpy.init(args=["dp-record", *ros_args], signal_handler_options=SignalHandlerOptions.NO)
    rec: Recorder | None = None
    try:
        rec = Recorder(a.output, names, storage=a.storage, meta=json.loads(a.meta) if a.meta else None)
        ex = make_executor()
        ex.add_node(rec)
        while rclpy.ok() and not stop["flag"]:
            ex.spin_once(timeout_sec=0.05)
    except ExternalShutdownException:
        pass
    finally:
        if rec is not None:
            rec.close()
            print(json.dumps({"bag": str(rec.output), "counts": rec.counts}), flush=True)
            rec.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
