"""``dp-estimator``: /joint_states (+ /command torque) -> VelocityEstimator -> /state.

The torque driving the model prediction over a step is, by default (``torque_source``
"effort"), the measured effort of the sample that ends the step: the sim plant and the
CloudPendulum report the torque applied over the period just finished. "command" uses the
last /command instead (one period off with the platform's command latency); a sample without
effort falls back to it.

/state carries the continuous angles, the filtered velocity and, as effort, the last applied
torque, stamped with the *input* sample's stamp (the lock-step contract: the plant advances when a
/command with that stamp comes back). A rejected sample (NaN, out of range) publishes nothing, so
the supervisor's freshness rule zeroes the torque if rejections persist.

With ``follow_controller_model`` (default true) the Kalman prediction switches to a model the
NMPC adopted online (``/controller/model``, std_msgs/String JSON ``{t, params, source}``,
latched; see dp_nmpc/adaptive.py); the startup identification's message also carries
``measurement_delay_samples``, and the estimator then times each sample's values by it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace

import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from dp_model import BaseParams
from dp_model.settings import check_settings, setting
from dp_msgs_py import arrays_to_joint_state, joint_state_to_arrays, qos, topics
from dp_msgs_py.runtime import declare_dataclass, run_nodes, watch_dataclass

from .estimator import EstimatorConfig, VelocityEstimator


@dataclass(frozen=True)
class EstimatorNodeConfig:
    """Node-level parameters of ``EstimatorNode``."""

    params_file: str = setting("", "model file of the Kalman prediction; wins over 'params' "
                               "(\"\" = use 'params')")
    torque_source: str = setting("effort", "torque over a step: the sample's measured effort, "
                                 "or the last /command", choices=("effort", "command"),
                                 read_only=False)
    follow_controller_model: bool = setting(True, "predict with the model the NMPC adopted "
                                            "online (/controller/model)")

    def __post_init__(self) -> None:
        check_settings(self)


class EstimatorNode(Node):
    """Thin shell around ``VelocityEstimator``; parameters = ``EstimatorConfig`` +
    ``EstimatorNodeConfig``. Run-time fields of either apply on the next sample."""

    def __init__(self, **kw) -> None:
        super().__init__("estimator", **kw)
        cfg = declare_dataclass(self, EstimatorConfig)
        self.node_config = nc = declare_dataclass(self, EstimatorNodeConfig)
        self._torque_source = nc.torque_source
        if nc.params_file:
            cfg = replace(cfg, params=nc.params_file)
        self.estimator = VelocityEstimator(cfg)
        watch_dataclass(self, EstimatorConfig, lambda: self.estimator.config, self.estimator.set_config)
        watch_dataclass(self, EstimatorNodeConfig, lambda: self.node_config, self._set_node_config)
        self._tau = np.zeros(2)
        self._pub = self.create_publisher(JointState, topics.STATE, qos.CONTROL)
        self.create_subscription(JointState, topics.JOINT_STATES, self._on_sample, qos.CONTROL)
        self.create_subscription(JointState, topics.COMMAND, self._on_command, qos.CONTROL)
        if nc.follow_controller_model:
            self.create_subscription(String, topics.CONTROLLER_MODEL, self._on_model, qos.LATCHED)
        self.get_logger().info(f"estimator method '{cfg.method}', model '{cfg.params}'")

    def _set_node_config(self, nc: EstimatorNodeConfig) -> None:
        self.node_config = nc
        self._torque_source = nc.torque_source

    def _on_model(self, msg: String) -> None:
        """A model the NMPC identified online: predict with it from now on."""
        try:
            data = json.loads(msg.data)
            params = BaseParams(**{k: float(v) for k, v in data["params"].items()})
            delay = data.get("measurement_delay_samples")
            if delay is not None:
                self.estimator.set_measurement_delay(delay)
        except (ValueError, KeyError, TypeError, AttributeError) as e:
            self.get_logger().error(f"/controller/model: bad message ({type(e).__name__}: {e}); "
                                    "keeping the current model")
            return
        self.estimator.set_params(params)
        self.get_logger().info(f"estimator model from /controller/model (sha256 {params.sha256()[:12]})"
                               + ("" if delay is None else f", measurement delay {delay} samples"))

    def _on_command(self, msg: JointState) -> None:
        try:
            tau = joint_state_to_arrays(msg)[3]
        except ValueError:
            return
        if tau is not None and np.all(np.isfinite(tau)):
            self._tau = tau

    def _on_sample(self, msg: JointState) -> None:
        try:
            t, q_raw, dq_hw, effort = joint_state_to_arrays(msg)
        except ValueError as e:
            self.get_logger().warning(f"bad /joint_states: {e}", throttle_duration_sec=1.0)
            return
        if q_raw is None:
            q_raw = np.full(2, np.nan)
        tau = self._tau
        if self._torque_source == "effort" and effort is not None and np.all(np.isfinite(effort)):
            tau = effort
        q, dq = self.estimator.update(t, q_raw, dq_hw, tau)
        if self.estimator.rejected:
            self.get_logger().warning(
                f"rejected sample at t={t:.4f} ({self.estimator.counters.rejected} so far)",
                throttle_duration_sec=1.0)
            return
        self._pub.publish(arrays_to_joint_state(msg.header.stamp, q, dq, self._tau))


def main(args: list[str] | None = None) -> int:
    return run_nodes([EstimatorNode], args)


if __name__ == "__main__":
    raise SystemExit(main())
