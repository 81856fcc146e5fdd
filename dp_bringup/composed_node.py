"""The composed hardware process: bridge, estimator, NMPC and supervisor answering in one thread.

``python -m dp_bringup.composed_node --ros-args ...`` (what ``dp-bringup hardware --composed``
starts, beside the recorder).  The node is the CloudPendulum bridge (``cloudpendulum_bridge``:
every ``BridgeConfig`` / ``BridgeNodeConfig`` parameter, the same booking, warm-up, local limits
and exits) whose loop thread answers each sample itself with ``control_chain.ControlChain``:
read -> estimate -> feedback -> supervise -> send, then prepare, ros2_control-style.  No
message, executor or other process is on that path, so the answer does not depend on a
scheduling privilege.

The topics of the separate nodes are still published, for monitoring and recording, from the
chain's records once the loop has finished an iteration (``/joint_states``, ``/state``,
``/nmpc/command``, ``/nmpc/diagnostics``, ``/command``, ``/safety/status`` of the supervisor on
each change, ``/controller/mode``, ``/controller/model``, ``/bridge/timing``, ``/reference`` and
``/reference/info`` latched).  With ``chain.publisher: inline`` the loop thread publishes them
itself, after the send and the preparation; those rclpy calls were about 45 % of its CPU.  With
``process`` it only pickles each iteration's records into a non-blocking pipe, and a child
process at a higher nice value publishes the same topics (``publisher_process``; decision
0041); ``/reference``, ``/reference/info`` and ``/hardware/torque_live`` stay with this node.  A
publisher thread (``thread``) holds the GIL while the scheduler may preempt it: beside two
CPU-bound processes it gave 5x the late answers (decision 0031).  The bridge's own
``/safety/status`` as before.  Nothing published comes before the sample's send, and a
publishing error never reaches the loop.

Parameters besides the bridge's: ``chain.*`` (``ComposedConfig``: robot, mode, model and
reference files, recovery, adaptation, NMPC overrides), ``estimator.*`` (``EstimatorConfig``),
``supervisor.*`` (``SupervisorConfig``; robot, period and passive assist follow ``chain.*`` and
the bridge).  Start-up: the reference is loaded (its sha256 must match the model, as
``dp-nmpc`` checks) and the controller built in the constructor, before the executor spins, so
the cell is booked only once the controller exists (docs/decisions/0013); a failure books
nothing (exit code 2).  Every exit path ends as the bridge's do: zero torque, stop_experiment;
a zero ``/command`` is published last.  GC is frozen after the build and generation 0 collected
after each ``prepare``; the GIL switch interval is ``chain.switch_interval_s`` (the loop thread
waits at most that long for another thread: the executor's, or a publisher thread).
"""

from __future__ import annotations

import json
import sys
import threading
from collections import deque
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory

import dp_model
from dp_estimator.estimator import EstimatorConfig, VelocityEstimator
from dp_hardware_bridge.cloudpendulum import TIMING_FIELDS, Reading
from dp_hardware_bridge.cloudpendulum_node import CloudPendulumBridgeNode
from dp_hardware_bridge.supervisor import SafetySupervisor, SupervisorConfig
from dp_model.robots import ROBOTS
from dp_model.settings import check_settings, setting
from dp_msgs_py import (
    command_to_joint_state,
    json_msg,
    ns_to_time,
    qos,
    reference_to_trajectory,
    topics,
)
from dp_msgs_py.runtime import GcControl, declare_dataclass, run_nodes
from dp_nmpc.config import load_config
from dp_nmpc.factory import build_controller
from dp_reference.reference_file import load_reference, shipped_reference_path

from .control_chain import ControlChain, Sample
from .publisher_process import PublisherProcess, SamplePublishers, encode, frame


@dataclass(frozen=True)
class ComposedConfig:
    """What the composed process controls with (parameters ``chain.*``, read-only)."""

    robot: str = setting("pendubot", "robot", choices=tuple(ROBOTS))
    mode: str = setting("compliant", "compliant or assisted", choices=("compliant", "assisted"))
    params_file: str = setting("", "model of the controller and the estimator (\"\" = shipped "
                               "cell203)")
    reference_file: str = setting("", "reference .npz (\"\" = the shipped one of robot/mode); "
                                  "its params_sha256 must match the model")
    recovery: bool = setting(True, "recovery: brake and swing up again when the upright is lost")
    adaptation: bool = setting(False, "with recovery: online identification + re-planning")
    startup: bool = setting(True, "with recovery: identify the cell before the first swing-up as the "
                            "robot file's startup: section says (false = never)")
    nmpc_overrides: str = setting("{}", "JSON object of NmpcConfig fields")
    publisher: str = setting("process", "who publishes the monitoring topics: the loop thread after "
                             "the send and the preparation (inline), a publisher thread (thread: "
                             "it competes for the GIL, decision 0031), or a child process fed "
                             "through a pipe (process, decision 0041)",
                             choices=("inline", "thread", "process"))
    publisher_nice: int = setting(10, "process: the publisher's nice value, so the loop thread "
                                  "preempts it (raising nice needs no privilege)", min=0, max=19)
    switch_interval_s: float = setting(0.0002, "GIL switch interval (sys.setswitchinterval): "
                                       "the longest the loop waits for another thread",
                                       unit="s", min=0.0, min_exclusive=True, max=0.005)

    def __post_init__(self) -> None:
        check_settings(self)
        try:
            ok = isinstance(json.loads(self.nmpc_overrides or "{}"), dict)
        except json.JSONDecodeError as e:
            raise ValueError(f"ComposedConfig.nmpc_overrides: not JSON ({e})") from None
        if not ok:
            raise ValueError("ComposedConfig.nmpc_overrides: expected a JSON object of NmpcConfig fields")


def _startup(c: ComposedConfig) -> dict[str, Any] | bool:
    """The robot file's startup section, its fit in a child process (real time), or off."""
    from dp_nmpc.startup import load_startup_config

    on = c.startup and c.recovery               # it hands over to a braking controller
    return {"enabled": load_startup_config(c.robot).enabled, "executor": "process"} if on else False


def build_chain(node_config: ComposedConfig, control_period_s: float,
                estimator_config: EstimatorConfig | None = None,
                supervisor_config: SupervisorConfig | None = None,
                wall_s: Any = None) -> tuple[ControlChain, Any]:
    """The chain of ``node_config`` and the reference it tracks (``dp_reference`` file)."""
    c = node_config
    params = dp_model.load_params(c.params_file or dp_model.shipped_params_path())
    path = c.reference_file or shipped_reference_path(c.robot, c.mode)
    ref = load_reference(path, params=params, robot=c.robot, mode=c.mode)   # sha256 checked
    nmpc = load_config(c.robot, c.mode, **{**json.loads(c.nmpc_overrides or "{}"),
                                           "control_period_s": control_period_s})
    adaptation: bool | dict[str, Any] = ({"executor": "process", "enabled": True}
                                         if c.recovery and c.adaptation else False)
    controller = build_controller(c.robot, c.mode, params, reference=(ref.X, ref.U, ref.dt),
                                  nmpc=nmpc, recovery=bool(c.recovery), adaptation=adaptation,
                                  startup=_startup(c))
    ec = estimator_config or EstimatorConfig()
    if c.params_file and "params" in {f.name for f in fields(ec)}:
        ec = replace(ec, params=c.params_file)
    sc = supervisor_config or SupervisorConfig(robot=c.robot, control_period_s=control_period_s,
                                               allow_passive_assist=c.mode == "assisted")
    kw = {} if wall_s is None else {"wall_s": wall_s}
    return ControlChain(VelocityEstimator(ec), controller, SafetySupervisor(sc), **kw), ref


class ComposedBridgeNode(CloudPendulumBridgeNode):
    """``cloudpendulum_bridge`` answering in its loop thread (module docstring)."""

    def __init__(self, client: Any = None, token: Any = None, **kw: Any) -> None:
        super().__init__(client, token, **kw)
        self.chain: ControlChain | None = None
        self._gc = GcControl()
        self._switch_interval = sys.getswitchinterval()
        self._wake = threading.Event()
        self._monitor_stop = threading.Event()
        self._monitor_thread: threading.Thread | None = None
        self._publish_errors = 0
        self._pubproc: PublisherProcess | None = None
        self._timing_rows: deque[list[float]] = deque(maxlen=512)
        self._live_pending = False
        self._last_stamp_ns: int | None = None
        if self.loop is None:
            return                                   # setup failed: nothing is booked
        # the loop answers itself: the graph's /command is not listened to
        for sub in list(self.subscriptions):
            if sub.topic_name == topics.COMMAND:
                self.destroy_subscription(sub)
        try:
            self.chain_config = cc = declare_dataclass(self, ComposedConfig, prefix="chain.")
            period = self.config.control_period_s
            ec = declare_dataclass(self, EstimatorConfig, prefix="estimator.")
            sc = declare_dataclass(self, SupervisorConfig, prefix="supervisor.", robot=cc.robot,
                                   control_period_s=period,
                                   allow_passive_assist=cc.mode == "assisted")
            self.chain, ref = build_chain(cc, period, ec, sc)
        except Exception as e:  # noqa: BLE001 - a bad model, reference or config books nothing
            self.loop = None
            self._fail_setup(e)
            return
        # the per-sample topics, as the publisher process has them (one definition of each)
        self._pubs = SamplePublishers(self, js=self._pub_js, status=self._pub_status,
                                      timing=self._pub_timing, with_timing=False)
        self._pub_cmd = self._pubs.cmd
        self._pub_ref = self.create_publisher(JointTrajectory, topics.REFERENCE, qos.LATCHED)
        self._pub_ref_info = self.create_publisher(String, topics.REFERENCE_INFO, qos.LATCHED)
        self._pub_ref.publish(reference_to_trajectory(ref.X, ref.U, ref.dt, self.get_clock().now().to_msg()))
        self._pub_ref_info.publish(json_msg(ref.summary()))
        self._log("info", f"composed answer path: {cc.robot}/{cc.mode}, reference {ref.summary()['file']}, "
                          f"recovery {cc.recovery}, adaptation {cc.adaptation}; controller built")
        sys.setswitchinterval(cc.switch_interval_s)
        self._gc.start()
        if cc.publisher == "thread":
            self._monitor_thread = threading.Thread(target=self._monitor, name="composed_publisher",
                                                    daemon=True)
            self._monitor_thread.start()
        elif cc.publisher == "process":
            try:
                wait = min(self.node_config.wait_for_graph_s, 2.0)   # for the recorder to match it
                self._pubproc = PublisherProcess.start(self.context.get_domain_id(), nice=cc.publisher_nice,
                                                       wait_for_subscribers_s=wait)
            except (OSError, RuntimeError) as e:     # monitoring falls back; the control path is the same
                self._log("warning", f"publisher process failed to start ({e}); publishing inline")

    # -------------------------------------------------------- loop thread (the critical path)

    def _on_sample(self, r: Reading) -> None:
        """Nothing here: the sample is published with its answer, after the iteration."""

    def _command(self, reading: Reading, deadline: float) -> tuple[np.ndarray, int] | None:
        return self.chain.answer(reading.stamp_ns, reading.q, reading.dq, reading.tau)

    def _on_tick(self, values: dict[str, float]) -> None:
        self.chain.after_send()
        self._gc.idle()
        if self._pub_timing is not None:
            self._timing_rows.append([values[k] for k in TIMING_FIELDS])
        if self._monitor_thread is not None:
            self._wake.set()
        elif self._pubproc is not None:
            self._send_now()
        else:
            self._publish_now()                      # inline (or the process failed to start)

    def _on_live(self, r: Reading) -> None:
        self.chain.go_live()
        self._live_pending = True                  # published with the records

    # -------------------------------------------------------- publishing (inline or thread)

    def _publish_now(self) -> None:
        self._guarded(self._drain)

    def _send_now(self) -> None:
        """``process``: this iteration's records into the publisher's pipe (never blocks)."""
        self._guarded(self._send)

    def _guarded(self, publish: Any) -> None:
        try:
            publish()
        except Exception as e:  # noqa: BLE001 - monitoring must never touch the loop
            self._publish_errors += 1
            if self._publish_errors in (1, 10, 100) or self._publish_errors % 1000 == 0:
                self._log("warning", f"publishing failed ({self._publish_errors} times): "
                                     f"{type(e).__name__}: {e}")

    def _live_if_pending(self) -> None:
        if self._live_pending:
            self._live_pending = False
            super()._on_live(None)                  # /hardware/torque_live true, from here

    def _send(self) -> None:
        self._live_if_pending()
        recs, rows = self.chain.records, self._timing_rows
        samples = [recs.popleft() for _ in range(len(recs))]
        timing = [rows.popleft() for _ in range(len(rows))]
        if not samples and not timing:
            return
        if samples:
            self._last_stamp_ns = samples[-1].stamp_ns
        pp = self._pubproc
        enc = [encode(x) for x in samples]
        try:
            if pp.send(frame(enc, timing)):
                return
            for e in enc:                            # too large for one write: one by one
                if not pp.send(frame([e], [])):
                    self._pubs.sample(e)             # a long adaptation record: inline
            for row in timing:
                pp.send(frame([], [row]))
        except BrokenPipeError:                      # the child is gone: publish inline from now on
            self._pubproc = None
            self._log("warning", f"publisher process ended (exit code {pp.proc.poll()}); "
                                 "publishing inline")
            for e in enc:
                self._pubs.sample(e)
            for row in timing:
                self._pubs.timing_row(row)

    def _monitor(self) -> None:
        while not self._monitor_stop.is_set():
            self._wake.wait(0.05)
            self._wake.clear()
            self._publish_now()

    def _drain(self) -> None:
        self._live_if_pending()
        recs = self.chain.records
        while recs:
            try:
                s = recs.popleft()
            except IndexError:
                break
            self._publish_sample(s)
        rows = self._timing_rows
        while rows:
            try:
                row = rows.popleft()
            except IndexError:
                break
            self._pubs.timing_row(row)

    def _publish_sample(self, s: Sample) -> None:
        self._last_stamp_ns = s.stamp_ns
        self._pubs.sample(encode(s))

    def _stop_monitor(self) -> None:
        t = self._monitor_thread
        if t is not None:
            self._monitor_thread = None
            self._monitor_stop.set()
            self._wake.set()
            t.join(timeout=2.0)
        pp = self._pubproc
        if pp is not None:
            self._send_now()                         # what is left, then the child ends
            self._pubproc = None
            code = pp.close()
            self._log("info" if code == 0 and not pp.dropped else "warning",
                      f"publisher process: {pp.frames} frames, {pp.dropped} dropped (pipe full), "
                      f"exit code {code}")
            return
        self._publish_now()                          # what is left, from this thread

    # -------------------------------------------------------- every exit path

    def _finish(self) -> None:
        if self.done:
            return
        if self.chain is not None:
            self.chain.stop()
            self._stop_monitor()
            last = self._last_stamp_ns
            stamp = ns_to_time(last) if last else self.get_clock().now().to_msg()
            self._pub_cmd.publish(command_to_joint_state(stamp, (0.0, 0.0)))   # the last /command: zero
            self._log("info", f"composed chain: {self.chain.counters()}")
        super()._finish()

    def on_shutdown(self) -> None:
        try:
            super().on_shutdown()
        finally:
            if self.chain is not None:
                self.chain.controller.close()
                self._gc.stop()
                sys.setswitchinterval(self._switch_interval)


def main(args: list[str] | None = None) -> int:
    return run_nodes([ComposedBridgeNode], args)


__all__ = ["ComposedBridgeNode", "ComposedConfig", "build_chain", "main"]


if __name__ == "__main__":
    raise SystemExit(main())
