"""Hardware start-up: zero torque until the graph answers, /hardware/torque_live, the NMPC clock.

The warm-up logic runs on a virtual clock; the fixed-latency schedule is a real-time test."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from conftest import VirtualClock, unless_host_stole
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, String
from trajectory_msgs.msg import JointTrajectory

from dp_hardware_bridge.cloudpendulum import BridgeConfig, BridgeLoop, CloudPendulumSession, Secret
from dp_hardware_bridge.cloudpendulum_node import TORQUE_LIVE, CloudPendulumBridgeNode
from dp_hardware_bridge.fake_client import VALID_TOKEN, FakeClient
from dp_hardware_bridge.sim_plant import SimPlantConfig
from dp_msgs_py import (
    arrays_to_joint_state,
    command_to_joint_state,
    joint_state_to_arrays,
    qos,
    reference_to_trajectory,
    topics,
)
from dp_msgs_py.runtime import (
    CpuSteal,
    make_executor,
    restore_thread_priority,
    set_thread_priority,
    spin_until,
)
from dp_nmpc.node import NmpcNode
from dp_reference.reference_file import load_shipped_reference


def _loop(source, client=None, clock: VirtualClock | None = None, **cfg):
    """One booking; on ``clock`` (virtual) if given, else on the wall clock."""
    logs: list[tuple[str, str]] = []
    config = BridgeConfig(**{"experiment_type": "Acrobot", "experiment_time_s": 0.5, "record": False, **cfg})
    mono, sleep, wall_ns = ((time.monotonic, time.sleep, time.time_ns) if clock is None
                            else (clock.monotonic, clock.sleep, clock.time_ns))
    client = client or FakeClient(SimPlantConfig(period_s=0.001, substeps=2), robot="acrobot",
                                  monotonic=mono, sleep=sleep)
    session = CloudPendulumSession(client, Secret(VALID_TOKEN), config,
                                   log=lambda lv, t: logs.append((lv, t)), monotonic=mono, wall_ns=wall_ns)
    lived: list = []
    loop = BridgeLoop(session, source, on_live=lived.append, sleep=sleep)
    loop.run()
    return loop, client, lived, logs


@pytest.mark.unit
def test_zero_torque_until_the_graph_answers_then_live_once():
    loop, client, lived, logs = _loop(lambda r, d: ([0.0, 0.002], r.stamp_ns), clock=VirtualClock(),
                                      live_after_answers=10)
    assert loop.reason == "end_of_booking" and loop.live and loop.live_iteration == 10
    assert len(lived) == 1
    sent = np.array([t[1:] for t in client.torque_log])
    # start_experiment's zero, then 10 warm-up periods of zero, then the commands
    assert np.all(sent[1:11] == 0.0) and np.all(sent[11:-1, 1] == 0.002) and tuple(sent[-1]) == (0.0, 0.0)
    assert loop.stale == 0 and any("torque live after 10 samples" in t for _, t in logs)


@pytest.mark.unit
def test_a_silent_graph_goes_live_after_the_timeout_with_a_warning():
    loop, client, lived, logs = _loop(lambda r, d: None, clock=VirtualClock(), live_after_answers=10,
                                      live_timeout_s=0.1)
    assert loop.live and len(lived) == 1 and loop.stale == loop.iterations
    assert loop.live_iteration == 41                    # the iteration 0.1 s (40 periods) after the first
    assert any(lv == "warning" and "without 10 samples answered" in t for lv, t in logs)
    assert np.all(np.array([t[1:] for t in client.torque_log]) == 0.0)


@pytest.mark.realtime
def test_fixed_latency_sends_at_the_deadline_on_the_absolute_schedule():
    period, wait = 0.005, 0.6
    client = FakeClient(SimPlantConfig(period_s=0.001, substeps=2), robot="acrobot")
    answered: list[float] = []

    def source(r, deadline):
        answered.append(time.monotonic() - client._t0)      # session time: answered at once ...
        return [0.0, 0.002], r.stamp_ns

    # At real-time priority where permitted, as the bridge node runs its loop thread (measured:
    # at normal priority, with two benchmark processes on the two cores, 10 % of the sends were
    # more than 0.5 ms off the grid).
    _, prio = set_thread_priority(50)
    try:
        with CpuSteal() as steal:
            loop, client, _, _ = _loop(source, client, control_period_s=period, answer_wait_periods=wait,
                                       live_after_answers=0, experiment_time_s=1.0)
    finally:
        restore_thread_priority(prio)
    t_set = np.array([t[0] for t in client.torque_log[1:-1]])   # session time of each set_torque
    assert len(t_set) == len(answered) == loop.iterations
    with unless_host_stole(steal):
        # ... but sent at the deadline: a constant latency, 'wait' periods after the scheduled start
        hold = t_set - np.array(answered)
        assert 0.8 * wait * period < np.median(hold) < wait * period + 0.5e-3, hold  # + sleep overshoot
        assert np.percentile(hold, 90) - np.percentile(hold, 10) < 0.2 * period, hold
        # every send on the grid of the first one (absolute schedule, no drift over 190 periods)
        k = np.round((t_set - t_set[0]) / period)
        off = t_set - k * period
        assert np.percentile(np.abs(off - np.median(off)), 90) < 0.1 * period, off
        assert loop.iterations + loop.missed_periods >= 0.95 * (1.0 - loop.config.end_margin_s) / period - 2


class _Harness(Node):
    def __init__(self, ctx) -> None:
        super().__init__("startup_harness", context=ctx)
        ref = load_shipped_reference("pendubot", "compliant")
        self.ref_pub = self.create_publisher(JointTrajectory, topics.REFERENCE, qos.LATCHED)
        self.info_pub = self.create_publisher(String, topics.REFERENCE_INFO, qos.LATCHED)
        self.live_pub = self.create_publisher(Bool, TORQUE_LIVE, qos.LATCHED)
        self.state_pub = self.create_publisher(JointState, topics.STATE, qos.CONTROL)
        self.commands: list[np.ndarray] = []
        self.create_subscription(JointState, topics.NMPC_COMMAND,
                                 lambda m: self.commands.append(joint_state_to_arrays(m)[3]), qos.CONTROL)
        self.ref_pub.publish(reference_to_trajectory(ref.X, ref.U, ref.dt))
        self.info_pub.publish(String(data=json.dumps(ref.summary())))


@pytest.mark.ros
def test_nmpc_reference_clock_starts_when_torque_is_live(ros):
    node = NmpcNode(context=ros, parameter_overrides=[Parameter("torque_live_topic", value=TORQUE_LIVE)])
    h = _Harness(ros)
    ex = make_executor(ros)
    for n in (node, h):
        ex.add_node(n)

    def states(k0: int, n: int) -> None:
        for k in range(k0, k0 + n):
            count = len(h.commands)
            h.state_pub.publish(arrays_to_joint_state(1000.0 + k * 0.0025, [0.0, 0.0], [0.0, 0.0]))
            spin_until(ex, lambda c=count: len(h.commands) > c, timeout_s=2.0)

    try:
        assert spin_until(ex, lambda: node.controller is not None, timeout_s=60.0)
        states(0, 20)
        assert not node.started and node.updates == 0 and len(h.commands) >= 15
        assert all(np.all(c == 0.0) for c in h.commands)            # zero until torque is live
        h.live_pub.publish(Bool(data=True))
        assert spin_until(ex, lambda: node.started, timeout_s=5.0)
        states(20, 20)
        assert node.updates >= 15 and node.controller.t0 >= 1000.0 + 20 * 0.0025 - 1e-6
        assert any(np.any(c != 0.0) for c in h.commands[-15:])     # the swing-up torque
        h.live_pub.publish(Bool(data=False))
        assert spin_until(ex, lambda: not node.started, timeout_s=5.0)
    finally:
        for n in (node, h):
            ex.remove_node(n)
            n.destroy_node()
        ex.shutdown(timeout_sec=1.0)


@pytest.mark.ros
def test_bridge_publishes_torque_live_false_true_false(ros):
    client = FakeClient(SimPlantConfig(period_s=0.001, substeps=2), robot="acrobot")
    bridge = CloudPendulumBridgeNode(
        client=client, token=Secret(VALID_TOKEN), context=ros,
        parameter_overrides=[Parameter("experiment_type", value="Acrobot"),
                             Parameter("experiment_time_s", value=0.6), Parameter("record", value=False),
                             Parameter("live_after_answers", value=5),
                             Parameter("wait_for_graph_s", value=5.0)])
    echo = Node("startup_echo", context=ros)
    live: list[bool] = []
    pub = echo.create_publisher(JointState, topics.COMMAND, qos.CONTROL)
    echo.create_subscription(JointState, topics.JOINT_STATES,
                             lambda m: pub.publish(command_to_joint_state(m.header.stamp, (0.0, 0.02))),
                             qos.CONTROL)
    echo.create_subscription(Bool, TORQUE_LIVE, lambda m: live.append(bool(m.data)), qos.LATCHED)
    ex = make_executor(ros)
    for n in (bridge, echo):
        ex.add_node(n)
    try:
        assert spin_until(ex, lambda: bridge.done, timeout_s=15.0)
        spin_until(ex, lambda: len(live) >= 3, timeout_s=2.0)
    finally:
        for n in (bridge, echo):
            ex.remove_node(n)
            n.destroy_node()
        ex.shutdown(timeout_sec=1.0)
    # (false first is seen only if this late subscriber matched before the loop went live)
    assert True in live and live[-1] is False and live.index(True) <= 1
    assert bridge.loop.live and bridge.loop.reason == "end_of_booking"
    sent = np.array([t[1:] for t in client.torque_log])
    k = bridge.loop.live_iteration
    assert np.all(sent[1:k + 1] == 0.0) and np.count_nonzero(sent[:, 1] == 0.02) > 0.5 * len(sent)
