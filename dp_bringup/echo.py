"""``dp-echo TOPIC [--hz] [--once] [--count N] [--timeout S]``: ``ros2 topic echo`` / ``hz`` for
machines without ros2cli.

The type is discovered from the graph (``get_topic_names_and_types``); the QoS follows the
publishers (best effort if any publisher is best effort, transient-local if all are). Messages
print as YAML-like fields followed by ``---``, as ``ros2 topic echo`` does; ``--hz`` prints the
average rate, min/max period and SD once per second (``ros2 topic hz``).
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import time
from typing import Any

import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from dp_msgs_py.runtime import isolated_env_defaults, make_executor, spin_until

from .record import message_class


def _scalar(v: Any) -> str:
    if isinstance(v, str):
        return repr(v) if v == "" or v.strip() != v or ":" in v or v[:1] in "[{'\"-#" else v
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else (".nan" if math.isnan(v) else ("-.inf" if v < 0 else ".inf"))
    return str(v)


def _is_msg(v: Any) -> bool:
    return hasattr(v, "get_fields_and_field_types")


def to_yaml(msg: Any, indent: int = 0) -> str:
    """A message as ``ros2 topic echo`` prints it (nested fields indented, sequences as ``- v``)."""
    pad = "  " * indent
    lines: list[str] = []
    for name in msg.get_fields_and_field_types():
        v = getattr(msg, name)
        if _is_msg(v):
            lines.append(f"{pad}{name}:")
            lines.append(to_yaml(v, indent + 1))
        elif isinstance(v, (list, tuple)) or (hasattr(v, "tolist") and not isinstance(v, (bytes, str))):
            seq = list(v.tolist() if hasattr(v, "tolist") else v)
            if not seq:
                lines.append(f"{pad}{name}: []")
                continue
            lines.append(f"{pad}{name}:")
            for item in seq:
                if _is_msg(item):
                    sub = to_yaml(item, 0).split("\n")
                    lines.append(f"{pad}- {sub[0]}")
                    lines.extend(f"{pad}  {s}" for s in sub[1:])
                else:
                    lines.append(f"{pad}- {_scalar(item)}")
        else:
            lines.append(f"{pad}{name}: {_scalar(v)}")
    return "\n".join(line for line in lines if line != "")


def subscriber_qos(node: Node, topic: str) -> QoSProfile:
    """QoS that hears every publisher of ``topic``."""
    infos = node.get_publishers_info_by_topic(topic)
    best_effort = any(i.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT for i in infos)
    latched = bool(infos) and all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                      reliability=(ReliabilityPolicy.BEST_EFFORT if best_effort
                                   else ReliabilityPolicy.RELIABLE),
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ros_args = argv[argv.index("--ros-args"):] if "--ros-args" in argv else []
    p = argparse.ArgumentParser(prog="dp-echo", description=__doc__.split("\n\n")[0])
    p.add_argument("topic")
    p.add_argument("--hz", action="store_true", help="print the rate instead of the messages")
    p.add_argument("--once", action="store_true", help="print one message and exit")
    p.add_argument("--count", type=int, default=0, help="exit after N messages")
    p.add_argument("--timeout", type=float, default=0.0,
                   help="give up (exit 1) after S s without the topic or a message (0: wait forever)")
    a = p.parse_args(argv[:len(argv) - len(ros_args)])
    limit = 1 if a.once else a.count
    stop = {"flag": False}

    def _stop(signum, frame):
        stop["flag"] = True

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    isolated_env_defaults()
    rclpy.init(args=["dp-echo", *ros_args], signal_handler_options=SignalHandlerOptions.NO)
    node = Node(f"dp_echo_{abs(hash((time.time(), a.topic))) % 10**6}")
    ex = make_executor()
    ex.add_node(node)
    deadline = time.monotonic() + a.timeout if a.timeout > 0 else math.inf
    code = 0
    try:
        found: dict[str, list[str]] = {}

        def have_type() -> bool:
            found.update(dict(node.get_topic_names_and_types()))
            return stop["flag"] or bool(found.get(a.topic))

        wait_s = max(0.0, deadline - time.monotonic()) if a.timeout else 1e9
        if not spin_until(ex, have_type, timeout_s=wait_s, step_s=0.05) or stop["flag"]:
            print(f"dp-echo: topic {a.topic} not found in the graph", file=sys.stderr)
            return 1
        type_name = found[a.topic][0]
        stamps: list[float] = []
        seen = {"n": 0}

        def on_msg(msg: Any) -> None:
            seen["n"] += 1
            if a.hz:
                stamps.append(time.monotonic())
                return
            if limit and seen["n"] > limit:
                return
            print(to_yaml(msg), "---", sep="\n", flush=True)

        node.create_subscription(message_class(type_name), a.topic, on_msg, subscriber_qos(node, a.topic))
        last_report = time.monotonic()
        while not stop["flag"] and not (limit and seen["n"] >= limit):
            ex.spin_once(timeout_sec=0.05)
            now = time.monotonic()
            if seen["n"] == 0 and now > deadline:
                print(f"dp-echo: no message on {a.topic} within {a.timeout} s", file=sys.stderr)
                code = 1
                break
            if a.hz and now - last_report >= 1.0:
                last_report = now
                if len(stamps) >= 2:
                    d = [b - c for b, c in zip(stamps[1:], stamps[:-1], strict=False)][-10000:]
                    mean = sum(d) / len(d)
                    sd = math.sqrt(sum((x - mean) ** 2 for x in d) / len(d))
                    print(f"average rate: {1.0 / mean:.3f}\n\tmin: {min(d):.6f}s max: {max(d):.6f}s "
                          f"std dev: {sd:.6f}s window: {len(d) + 1}", flush=True)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    raise SystemExit(main())
