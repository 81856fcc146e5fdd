"""Hardware start-up: zero torque until the graph answers, /hardware/torque_live, the NMPC clock.

The warm-up logic runs on a virtual clock; the fixed-latency schedule is a real-time test."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from conftest import VirtualClock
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
    make_executor,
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


class _OvershootClock(VirtualClock):
    """A virtual clock whose every sleep overshoots by up to ``max_overshoot_s`` (seeded), as an
    OS sleep does: a schedule that counts from the last wake-up drifts by the sum of them."""

    def __init__(self, seed: int, max_overshoot_s: float) -> None:
        super().__init__()
        self.rng, self.max_overshoot_s = np.random.default_rng(seed), max_overshoot_s

    def sleep(self, d_s: float) -> None:
        super().sleep(max(float(d_s), 0.0) + self.rng.uniform(0.0, self.max_overshoot_s))


@pytest.mark.unit
def test_fixed_latency_sends_at_the_deadline_on_the_absolute_schedule():
    """On a virtual clock with overshooting sleeps, answers of varying cost and some answers
    later than the deadline: each send is at its deadline (or at once when the answer is later),
    the deadlines stay on the first one's grid, and late answers skip no slot.  The wall-clock
    accuracy of the same schedule is a machine figure: ``benchmarks/bridge_schedule.py``."""
    period, wait, over = 0.005, 0.6, 0.3e-3
    clock = _OvershootClock(seed=7, max_overshoot_s=over)
    client = FakeClient(SimPlantConfig(period_s=0.001, substeps=2), robot="acrobot", call_times="cell202",
                        monotonic=clock.monotonic, sleep=clock.sleep)
    deadlines, answered = [], []
    cost = np.random.default_rng(8)

    def source(r, deadline):
        n = len(answered)
        clock.t += 4e-3 if n % 25 == 24 else cost.uniform(0.0, 1.5e-3)   # a late answer every 25th
        deadlines.append(deadline - client._t0)
        answered.append(clock.monotonic() - client._t0)
        return [0.0, 0.002], r.stamp_ns

    loop, client, _, _ = _loop(source, client, clock=clock, control_period_s=period,
                               answer_wait_periods=wait, live_after_answers=0, experiment_time_s=1.0)
    t_set = np.array([t[0] for t in client.torque_log[1:-1]])   # session time of each set_torque
    deadlines, answered = np.array(deadlines), np.array(answered)
    assert len(t_set) == len(answered) == loop.iterations > 150
    early = answered < deadlines
    assert 0 < np.count_nonzero(~early) < 0.2 * early.size
    # sent at the deadline (plus one sleep's overshoot) when answered before it, else at once
    assert np.all(t_set[early] >= deadlines[early])
    assert np.all(t_set[early] - deadlines[early] <= over + 1e-9)
    assert np.allclose(t_set[~early], answered[~early])
    # every deadline on the first one's grid: no drift from 190 overshoots, none lost to a late answer
    k = (deadlines - deadlines[0]) / period
    assert np.allclose(k, np.round(k), atol=1e-6)
    assert np.all(np.diff(np.round(k)) >= 1)
    assert loop.iterations + loop.missed_periods >= (1.0 - loop.config.end_margin_s) / period - 2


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
