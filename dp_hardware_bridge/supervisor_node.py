"""``dp-safety-supervisor``: /nmpc/command -> SafetySupervisor -> /command, /safety/status.

A forwarded (or rule-zeroed) command keeps the /nmpc/command stamp (the stamp of the /state it
answers); zero commands of the watchdog or a trip carry the stamp of the latest /state. Time is
the node clock (``use_sim_time`` follows /clock); the watchdog timer runs on it at the control
rate and is re-armed by every command. /safety/status is published on every change of
(state, reason) and at ``status_rate_hz`` on the steady clock. ``~/reset`` (std_srvs/Trigger)
clears a trip. Limits and brake settings can be changed while it runs (``set_parameters``);
the others are read-only (``SupervisorConfig``).
"""

from __future__ import annotations

import time

from builtin_interfaces.msg import Time
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger

from dp_msgs_py import command_to_joint_state, joint_state_to_arrays, json_msg, qos, time_to_ns, topics
from dp_msgs_py.runtime import declare_dataclass, run_nodes, watch_dataclass

from .supervisor import SafetySupervisor, SupervisorConfig


class SupervisorNode(Node):
    """Thin shell around ``SafetySupervisor``; parameters = ``SupervisorConfig``."""

    def __init__(self, **kw) -> None:
        super().__init__("safety_supervisor", **kw)
        self.config = declare_dataclass(self, SupervisorConfig)
        self.sup = SafetySupervisor(self.config)
        watch_dataclass(self, SupervisorConfig, lambda: self.sup.config, self._set_config)
        self._state_stamp: Time | None = None
        self._last_status: tuple[str, str] | None = None
        self._cmd_pub = self.create_publisher(JointState, topics.COMMAND, qos.CONTROL)
        self._status_pub = self.create_publisher(String, topics.SAFETY_STATUS, qos.RELIABLE)
        self.create_subscription(JointState, topics.STATE, self._on_state, qos.CONTROL)
        self.create_subscription(JointState, topics.NMPC_COMMAND, self._on_command, qos.CONTROL)
        self.create_service(Trigger, "~/reset", self._on_reset)
        self._watchdog = self.create_timer(self.config.control_period_s, self._on_watchdog)
        # status heartbeat on the steady clock: it keeps flowing while a lock-step sim is frozen
        self.create_timer(1.0 / self.config.status_rate_hz, self._publish_status,
                          clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(
            f"robot {self.config.robot}, limit {self.config.main_limit_nm} N m, assist "
            f"{'allowed' if self.config.allow_passive_assist else 'forbidden'}")

    def _set_config(self, config: SupervisorConfig) -> None:
        self.sup.set_config(config)
        self.config = config

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _send(self, stamp: Time, tau) -> None:
        self._cmd_pub.publish(command_to_joint_state(stamp, tau))

    def _on_state(self, msg: JointState) -> None:
        try:
            t, q, dq, _ = joint_state_to_arrays(msg)
        except ValueError:
            t, q, dq = float("nan"), None, None
        now = self._now()
        self._state_stamp = msg.header.stamp
        if self.sup.on_state(t, q, dq, now):
            self.get_logger().error(f"TRIPPED: {self.sup.trip_reason}")
            self._send(msg.header.stamp, [0.0, 0.0])
        else:
            tau = self.sup.watchdog(now)       # checked at each sample too (control rate)
            if tau is not None:
                self._send(msg.header.stamp, tau)
        self._status_if_changed()

    def _on_command(self, msg: JointState) -> None:
        try:
            t, _, _, tau = joint_state_to_arrays(msg)
        except ValueError:
            t, tau = time_to_ns(msg.header.stamp) * 1e-9, None
        out = self.sup.on_command(t, tau, self._now())
        self._send(msg.header.stamp, out)
        self._watchdog.reset()                 # next check one period after this command
        self._status_if_changed()

    def _on_watchdog(self) -> None:
        tau = self.sup.watchdog(self._now())
        if tau is not None:
            self._send(self._state_stamp or self.get_clock().now().to_msg(), tau)
            self._status_if_changed()

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        response.success, response.message = self.sup.reset()
        self.get_logger().warning(f"reset requested: {response.message}")
        self._status_if_changed()
        return response

    def _status_if_changed(self) -> None:
        key = (self.sup.state, self.sup.reason)
        if key != self._last_status:
            self._publish_status()

    def _publish_status(self) -> None:
        self._last_status = (self.sup.state, self.sup.reason)
        self._status_pub.publish(json_msg(self.sup.status()))

    def on_shutdown(self) -> None:
        """Publish the zero /command before the context goes down: three times, 5 ms apart, since
        /command is best-effort and the last word must be zero (once, a loaded CI machine lost
        the single one and the run's bag ended on 16 mN m)."""
        stamp = self._state_stamp or self.get_clock().now().to_msg()
        for i in range(3):
            if i:
                time.sleep(0.005)
            self._send(stamp, [0.0, 0.0])


def main(args: list[str] | None = None) -> int:
    return run_nodes([SupervisorNode], args)


if __name__ == "__main__":
    raise SystemExit(main())
