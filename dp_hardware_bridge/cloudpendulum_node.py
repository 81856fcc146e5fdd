"""``dp-cloudpendulum-bridge``: a real CloudPendulum cell behind the sim plant's interface.

Topics (the same as ``dp-sim-plant`` in real-time mode, so the rest of the graph is unchanged):
publishes ``/joint_states`` (JointState, CONTROL QoS; names shoulder, elbow; position as the
hardware reports it, hardware velocity, measured effort; header.stamp = wall-clock sample time,
the mid of the get_position request), ``/safety/status`` (std_msgs/String JSON, RELIABLE, with
``"source": "cloudpendulum_bridge"``: phase waiting / booking / running / stopped, state ok /
stopped / tripped, stop reason and detail, livestream and video URLs, counters, the longest
request of each kind; on every change, at ``status_rate_hz``, and once more at shutdown) and
``/bridge/timing`` (std_msgs/Float64MultiArray, RELIABLE, one per loop iteration, fields in
``layout.dim[0].label``: ``cloudpendulum.TIMING_FIELDS``: the sample stamp, the loop period,
the duration of each request, the command age, whether it was stale, the torque sent);
``/hardware/torque_live`` (``TORQUE_LIVE``, std_msgs/Bool, LATCHED QoS: reliable, transient
local): false from the start, true once the loop forwards ``/command`` to the cell (after the
warm-up with zero torque, see ``cloudpendulum.BridgeLoop``), false again when the run ends; a
controller starts its reference clock on it (``dp-nmpc`` parameter ``torque_live_topic``);
subscribes ``/command`` (JointState effort, CONTROL QoS; the newest stamp wins; zero is sent when
it is older than ``command_timeout_periods`` control periods relative to the current sample).

The loop runs in its own thread (network requests never block the executor, executor callbacks
never delay a request), at ``realtime_priority`` (SCHED_FIFO if permitted, else nice -10, else
normal, logged; as ros2_control's controller manager does), with a ``timer_slack_s`` timer slack
(its sleeps end on time; no privilege needed): see ``cloudpendulum.BridgeLoop``.
Before booking, the node waits up to ``wait_for_graph_s`` until every topic of
``require_subscribers`` has a subscriber and every one of ``require_publishers`` a publisher (so
a slow controller start does not eat the booking).  The run ends (``done``, so ``run_nodes``
exits; ``exit_code`` 1 on a fault) on the booking's end time, a local safety trip, a server
error, a stall, or Ctrl-C / SIGTERM (``on_shutdown``); every path sends zero
torque and calls ``stop_experiment``.

The user token comes from ``$CLOUDPENDULUM_TOKEN`` or the file named by ``token_file`` (a dry-run
client, ``dp_hardware_bridge.fake_client``, brings its own: ``client_token``); it is not
a ROS parameter (parameters are visible to the whole graph and recorded in bags), and every log
line passes through ``cloudpendulum.mask``.

Parameters: every ``BridgeConfig`` and ``BridgeNodeConfig`` field, read-only, with its default
and description in the dataclass (``dp_hardware_bridge/config/cloudpendulum.yaml`` is generated
from them: ``python -m dp_bringup.params_files``).
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64MultiArray, MultiArrayDimension, String

from dp_model.settings import check_settings, setting
from dp_msgs_py import qos, topics
from dp_msgs_py.conversions import (
    joint_state_to_arrays,
    json_default,
    time_to_ns,
)
from dp_msgs_py.runtime import declare_dataclass, run_nodes, set_thread_priority, set_timer_slack

from .cloudpendulum import (
    NODE_NAME,
    STOP_REASONS,
    TIMING_FIELDS,
    BridgeConfig,
    BridgeLoop,
    ClientMissingError,
    CloudPendulumSession,
    Reading,
    Secret,
    TokenError,
    import_client_class,
    mask,
    read_token,
)

BRIDGE_TIMING = "/bridge/timing"
#: std_msgs/Bool, LATCHED: true while /command is forwarded to the cell.
TORQUE_LIVE = topics.TORQUE_LIVE


def timing_message() -> Float64MultiArray:
    """An empty ``/bridge/timing`` message whose layout names the ``TIMING_FIELDS`` columns."""
    msg = Float64MultiArray()
    n = len(TIMING_FIELDS)
    msg.layout.dim = [MultiArrayDimension(label=",".join(TIMING_FIELDS), size=n, stride=n)]
    return msg


@dataclass(frozen=True)
class BridgeNodeConfig:
    """Node-level parameters (wall-clock seconds)."""

    wait_for_graph_s: float = setting(60.0, "wait (at most) for the graph below before booking; "
                                      "0 = book at once", unit="s", min=0.0)
    require_subscribers: list[str] = setting([topics.JOINT_STATES], "topics that need a "
                                             "subscriber before booking")
    require_publishers: list[str] = setting([topics.COMMAND], "topics that need a publisher "
                                            "before booking")
    status_rate_hz: float = setting(10.0, "/safety/status heartbeat", unit="Hz", min=0.0,
                                    min_exclusive=True)
    publish_timing: bool = setting(True, "/bridge/timing, one Float64MultiArray per iteration")
    shutdown_timeout_s: float = setting(3.0, "how long on_shutdown waits for the loop to stop",
                                        unit="s", min=0.0)
    realtime_priority: int = setting(50, "SCHED_FIFO priority of the loop and executor threads; "
                                     "0 = normal", min=0, max=99)
    timer_slack_s: float = setting(1e-6, "the loop thread's timer slack (prctl, no privilege): "
                                   "how late its sleeps and timed waits may end; the kernel's "
                                   "default 50 us made each 70 us late (decision 0043); 0 = "
                                   "the default", unit="s", min=0.0, max=0.001)

    def __post_init__(self) -> None:
        check_settings(self)


class CloudPendulumBridgeNode(Node):
    """Node ``cloudpendulum_bridge``. ``client`` (tests) replaces ``client_module``'s ``Client()``.

    After a setup error (client missing, no token, bad parameters) the node logs the reason,
    sets ``done`` and ``exit_code`` 2, and books nothing.
    """

    def __init__(self, client: Any = None, token: Secret | None = None, **kw: Any) -> None:
        super().__init__(NODE_NAME, **kw)
        self.done = False
        self.exit_code = 0
        self.setup_error = ""
        self._token: Secret | None = token
        self.loop: BridgeLoop | None = None
        self._thread: threading.Thread | None = None
        self._cmd: tuple[np.ndarray, int] | None = None
        self._cmd_cond = threading.Condition()
        self._last_status: tuple[str, str] | None = None
        self._t_created = time.monotonic()
        self.node_config: BridgeNodeConfig = declare_dataclass(self, BridgeNodeConfig)
        try:
            self.config: BridgeConfig = declare_dataclass(self, BridgeConfig)
            if client is None:
                client = import_client_class(self.config.client_module)()
            if self._token is None:
                self._token = client_token(client, self.config.token_file)
        except (ClientMissingError, TokenError, ValueError) as e:
            self._fail_setup(e)
            return
        self.session = CloudPendulumSession(client, self._token, self.config, log=self._log)
        self.loop = BridgeLoop(self.session, self._command, on_sample=self._on_sample, on_tick=self._on_tick,
                               on_live=self._on_live)
        self.priority = ""
        # run_nodes gives the executor thread the same priority: it takes the GIL for every
        # callback, and a preempted low-priority GIL holder would stall the loop thread.
        self.executor_priority = self.node_config.realtime_priority
        self._pub_js = self.create_publisher(JointState, topics.JOINT_STATES, qos.CONTROL)
        self._pub_live = self.create_publisher(Bool, TORQUE_LIVE, qos.LATCHED)
        self._pub_live.publish(Bool(data=False))
        self._js = JointState()
        self._js.name = list(topics.JOINT_NAMES)
        self._pub_status = self.create_publisher(String, topics.SAFETY_STATUS, qos.RELIABLE)
        self._pub_timing = (self.create_publisher(Float64MultiArray, BRIDGE_TIMING, qos.RELIABLE)
                            if self.node_config.publish_timing else None)
        self.create_subscription(JointState, topics.COMMAND, self._on_command, qos.CONTROL)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(1.0 / self.node_config.status_rate_hz, self._on_status_timer, clock=steady)
        self.create_timer(0.05, self._supervise, clock=steady)
        self._timing_msg = timing_message()
        c = self.config
        dry = getattr(client, "dry_run_token", None)
        source = ("the fake client (dry run)" if dry and self._token.reveal() == dry
                  else c.token_file or "$CLOUDPENDULUM_TOKEN")
        self._log("info", f"{c.experiment_type} on cell {c.cell_id} for {c.experiment_time_s:g} s at "
                          f"{1 / c.control_period_s:.0f} Hz; local limits |tau| <= {c.torque_limit_nm} N m, "
                          f"|dq| <= {c.velocity_abort_rad_s} rad/s; token (***) from {source}")

    # -------------------------------------------------------- logging (always masked)

    def _log(self, level: str, text: str) -> None:
        text = mask(text, self._token)
        log = self.get_logger()      # one call site per severity (rclpy caches the severity per site)
        if level == "error":
            log.error(text)
        elif level == "warning":
            log.warning(text)
        else:
            log.info(text)

    def _fail_setup(self, e: Exception) -> None:
        self.setup_error = mask(str(e), self._token)
        self._log("error", f"cannot start: {self.setup_error}")
        self.done = True
        self.exit_code = 2

    # -------------------------------------------------------- graph side (executor thread)

    def _on_command(self, msg: JointState) -> None:
        try:
            _, _, _, tau = joint_state_to_arrays(msg)
        except ValueError as e:
            self._log("warning", f"ignoring /command: {e}")
            return
        if tau is None or not np.all(np.isfinite(tau)):
            return
        t_ns = time_to_ns(msg.header.stamp)
        with self._cmd_cond:
            if self._cmd is None or t_ns >= self._cmd[1]:
                self._cmd = (tau, t_ns)
                self._cmd_cond.notify_all()

    def _graph_ready(self) -> bool:
        nc = self.node_config
        return (all(self.count_subscribers(t) > 0 for t in nc.require_subscribers)
                and all(self.count_publishers(t) > 0 for t in nc.require_publishers))

    def _supervise(self) -> None:
        """Start the loop once the graph is ready; watch it for stalls; finish when it ends."""
        loop = self.loop
        if loop is None or self.done:
            return
        if self._thread is None:
            waited = time.monotonic() - self._t_created
            ready = self._graph_ready()
            if ready or waited >= self.node_config.wait_for_graph_s:
                if not ready:
                    self._log("warning", f"graph not ready after {waited:.1f} s (subscribers "
                                         f"{self.node_config.require_subscribers}, publishers "
                                         f"{self.node_config.require_publishers}): booking anyway")
                self._thread = threading.Thread(target=self._run_loop, name="cloudpendulum_loop", daemon=True)
                self._thread.start()
            self._status_if_changed()
            return
        if loop.check_stall():
            self._status_if_changed()
        if loop.finished.is_set():
            self._finish()
        else:
            self._status_if_changed()

    def _finish(self) -> None:
        if self.done:
            return
        loop = self.loop
        self.exit_code = 1 if loop.fault else 0
        self._pub_live.publish(Bool(data=False))
        self._publish_status()
        level = "error" if loop.fault else "info"
        self._log(level, f"run ended: {loop.reason}{' (' + loop.detail + ')' if loop.detail else ''}; "
                         f"video {self.session.video_url or '-'}; {loop.iterations} iterations, "
                         f"{loop.stale} stale commands, {loop.overruns} overruns; answer timing "
                         f"{json.dumps(loop.timing_summary(), default=json_default)}")
        self.done = True

    # -------------------------------------------------------- loop side (loop thread)

    def _run_loop(self) -> None:
        self.priority, _ = set_thread_priority(self.node_config.realtime_priority)
        if self.node_config.realtime_priority > 0:
            self._log("info" if self.priority.startswith("SCHED_FIFO") else "warning",
                      f"loop thread: {self.priority}")
        if self.node_config.timer_slack_s > 0:
            self._log("info", f"loop thread: {set_timer_slack(self.node_config.timer_slack_s)}")
        self.loop.run()

    def _on_live(self, r: Reading) -> None:
        self._pub_live.publish(Bool(data=True))

    def _command(self, reading: Reading, deadline: float) -> tuple[np.ndarray, int] | None:
        """The newest /command, waiting until ``deadline`` for the one answering ``reading``."""
        with self._cmd_cond:
            self._cmd_cond.wait_for(lambda: self._cmd is not None and self._cmd[1] >= reading.stamp_ns,
                                    timeout=max(0.0, deadline - time.monotonic()))
            return self._cmd

    def _on_sample(self, r: Reading) -> None:
        m = self._js                       # one message, refilled (what arrays_to_joint_state builds)
        sec, ns = divmod(r.stamp_ns, 1_000_000_000)
        m.header.stamp.sec, m.header.stamp.nanosec = int(sec), int(ns)
        m.position = [float(r.q[0]), float(r.q[1])]
        m.velocity = [float(r.dq[0]), float(r.dq[1])]
        m.effort = [float(r.tau[0]), float(r.tau[1])]
        self._pub_js.publish(m)

    def _on_tick(self, values: dict[str, float]) -> None:
        if self._pub_timing is not None:
            self._timing_msg.data = [values[k] for k in TIMING_FIELDS]
            self._pub_timing.publish(self._timing_msg)

    # -------------------------------------------------------- status

    def status(self) -> dict[str, Any]:
        if self.loop is None:
            return {"source": NODE_NAME, "phase": "stopped", "state": "tripped", "reason": "setup_error",
                    "detail": self.setup_error}
        st = self.loop.status()
        if self._thread is None:
            st["phase"] = "waiting"
        return st

    def _status_if_changed(self) -> None:
        loop = self.loop
        key = (loop.phase if self._thread else "waiting", loop.reason)
        if key != self._last_status:
            self._publish_status()

    def _on_status_timer(self) -> None:
        if not self.done:
            self._publish_status()

    def _publish_status(self) -> None:
        if self.loop is not None:
            self._last_status = (self.loop.phase if self._thread else "waiting", self.loop.reason)
        text = mask(json.dumps(self.status(), sort_keys=True, default=json_default), self._token)
        self._pub_status.publish(String(data=text))

    # -------------------------------------------------------- every exit path

    def on_shutdown(self) -> None:
        """Ctrl-C / SIGTERM / end: stop the loop (zero torque, stop_experiment), report."""
        loop = self.loop
        if loop is None:
            return
        loop.request_stop("shutdown")
        if self._thread is not None:
            self._thread.join(timeout=self.node_config.shutdown_timeout_s)
        if self._thread is None or self._thread.is_alive():
            # never started, or stuck in a request: stop from here (idempotent)
            loop._end("shutdown" if self._thread is None else "stall",
                      "" if self._thread is None else "loop did not stop within shutdown_timeout_s")
            self.session.stop(loop.reason)
            loop.phase = "stopped"
            loop.finished.set()
        self._finish()

    def destroy_node(self) -> None:
        if self.loop is not None and not self.loop.finished.is_set():
            self.on_shutdown()
        super().destroy_node()


def client_token(client: Any, token_file: str = "") -> Secret:
    """The user token for ``client``: ``read_token(token_file)``; if none is configured and the
    client is a dry-run double (it has ``dry_run_token``, as the fake client does), that one,
    so a dry run needs no token."""
    try:
        return read_token(token_file)
    except TokenError:
        dry = getattr(client, "dry_run_token", None)
        if isinstance(dry, str) and dry:
            return Secret(dry)
        raise


def main(args: list[str] | None = None) -> int:
    return run_nodes([CloudPendulumBridgeNode], args)


__all__ = ["BRIDGE_TIMING", "BridgeNodeConfig", "CloudPendulumBridgeNode", "STOP_REASONS", "client_token",
           "main"]


if __name__ == "__main__":
    raise SystemExit(main())
