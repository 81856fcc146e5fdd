"""``dp-reference-server``: load a reference file and publish it latched (transient-local).

Parameters: ``robot``, ``mode`` (pick the shipped file when ``reference_file`` is empty),
``reference_file``, ``params_file`` (optional: the file's sha256 must match it).
Publishes ``/reference`` (trajectory_msgs/JointTrajectory) and ``/reference/info``
(std_msgs/String JSON: robot, mode, params_sha256, dt, T, hold_s, nodes, file).
"""

from __future__ import annotations

from dataclasses import dataclass

from rclpy.node import Node
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory

from dp_model import load_params
from dp_model.robots import ROBOTS
from dp_model.settings import check_settings, setting
from dp_msgs_py import json_msg, qos, reference_to_trajectory, topics
from dp_msgs_py.runtime import declare_dataclass, run_nodes

from .reference_file import Reference, load_reference, shipped_reference_path


@dataclass(frozen=True)
class ReferenceServerConfig:
    """Parameters of ``reference_server`` (read-only: the reference is published once)."""

    robot: str = setting("acrobot", "robot of the shipped reference", choices=tuple(ROBOTS))
    mode: str = setting("compliant", "mode of the shipped reference",
                        choices=("compliant", "assisted"))
    reference_file: str = setting("", "reference .npz; \"\" = the shipped "
                                  "{robot}_{mode}_cell203.npz")
    params_file: str = setting("", "parameter file the reference's sha256 must match; \"\" = "
                               "no check")

    def __post_init__(self) -> None:
        check_settings(self)


def load_for_config(cfg: ReferenceServerConfig) -> Reference:
    """The reference a server with ``cfg`` publishes (validated; sha256-checked if params_file)."""
    path = cfg.reference_file or shipped_reference_path(cfg.robot, cfg.mode)
    params = load_params(cfg.params_file) if cfg.params_file else None
    robot = None if cfg.reference_file else cfg.robot
    mode = None if cfg.reference_file else cfg.mode
    return load_reference(path, params=params, robot=robot, mode=mode)


class ReferenceServer(Node):
    """Publishes one reference once, on latched topics, so late subscribers still get it."""

    def __init__(self, **kw) -> None:
        super().__init__("reference_server", **kw)
        self.config = declare_dataclass(self, ReferenceServerConfig)
        self.reference = load_for_config(self.config)
        self._pub = self.create_publisher(JointTrajectory, topics.REFERENCE, qos.LATCHED)
        self._info = self.create_publisher(String, topics.REFERENCE_INFO, qos.LATCHED)
        ref = self.reference
        self._pub.publish(reference_to_trajectory(ref.X, ref.U, ref.dt, self.get_clock().now().to_msg()))
        self._info.publish(json_msg(ref.summary()))
        s = ref.summary()
        self.get_logger().info(f"published {s['file']}: {ref.robot}/{ref.mode}, {ref.nodes} nodes, "
                               f"T = {s['T']} s, params {ref.params_sha256[:12]}")


def main(args: list[str] | None = None) -> int:
    return run_nodes([ReferenceServer], args)


if __name__ == "__main__":
    raise SystemExit(main())
