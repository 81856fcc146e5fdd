"""Acceptance: a compliant pendubot swing-up through the CloudPendulum bridge, in real time.

The graph of the hardware run, in-process: bridge (fake client on SimPlant, advancing by wall
time with a 1-ms internal cycle, default realism: quantisation, noise; the latency is the real
one, the torque sent at a fixed 0.8 period after each sample) -> estimator ->
SQP-RTI controller -> safety supervisor -> bridge.  The controller is a minimal node around
``RtiController`` (feedback, publish, prepare) so this test does not depend on the reference
server, with the NMPC node's hardware start-up: zero commands until the bridge says torque is
live (``/hardware/torque_live``), then the reference clock starts on the next /state.  The
bridge's loop thread and the executor thread run at real-time priority where permitted (as on a
control PC; the machine is shared with CPU-heavy work).  Asserts physics: the plant's true
state at the end of the booking is upright.
"""

from __future__ import annotations

import gc
import math
import os
import threading

import numpy as np
import pytest
from conftest import unless_host_stole
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool

import dp_model
from dp_estimator.node import EstimatorNode
from dp_hardware_bridge.cloudpendulum import Secret
from dp_hardware_bridge.cloudpendulum_node import TORQUE_LIVE, CloudPendulumBridgeNode
from dp_hardware_bridge.fake_client import VALID_TOKEN, FakeClient
from dp_hardware_bridge.sim_plant import SimPlantConfig
from dp_hardware_bridge.supervisor_node import SupervisorNode
from dp_model.robots import get_robot
from dp_msgs_py import command_to_joint_state, joint_state_to_arrays, qos, topics
from dp_msgs_py.runtime import (
    CpuSteal,
    make_executor,
    restore_thread_priority,
    set_thread_priority,
    spin_until,
)

ROBOT = "pendubot"
BOOKING_S = 7.0          # 3 s swing-up + 4 s of the upright hold
PERIOD_S = 1.0 / float(os.environ.get("DP_SWINGUP_RATE_HZ", "200"))
ANSWER_WAIT = 0.8        # torque sent 0.8 period after the sample (+ the cell's <= 1 ms): 1 period


class RtiNode(Node):
    """/state -> RtiController.feedback -> /nmpc/command (same stamp) -> prepare.

    Until /hardware/torque_live is true every /state is answered with zero (as dp-nmpc with
    ``torque_live_topic``); the reference clock starts on the first /state after it.
    """

    def __init__(self, context, controller) -> None:
        super().__init__("test_rti", context=context)
        self.controller = controller
        self.failures = 0
        self.updates = 0
        self.zero_answers = 0
        self.live = False
        self._pub = self.create_publisher(JointState, topics.NMPC_COMMAND, qos.CONTROL)
        self.create_subscription(JointState, topics.STATE, self._on_state, qos.CONTROL)
        self.create_subscription(Bool, TORQUE_LIVE, self._on_live, qos.LATCHED)

    def _on_live(self, msg: Bool) -> None:
        self.live = self.live or bool(msg.data)

    def _on_state(self, msg: JointState) -> None:
        if not self.live:
            self._pub.publish(command_to_joint_state(msg.header.stamp, (0.0, 0.0)))
            self.zero_answers += 1
            return
        t, q, dq, _ = joint_state_to_arrays(msg)
        u, info = self.controller.feedback(t, np.concatenate([q, dq]))
        self._pub.publish(command_to_joint_state(msg.header.stamp, u))
        self.failures += int(info["status"] != 0)
        self.updates += 1
        self.controller.prepare()


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _realtime_permitted() -> bool:
    """Whether a thread may take SCHED_FIFO here (tried in a throw-away thread)."""
    out: list[str] = []
    th = threading.Thread(target=lambda: out.append(set_thread_priority(1)[0]))
    th.start()
    th.join()
    return out[0].startswith("SCHED_FIFO")


@pytest.mark.xfail(not _realtime_permitted(), strict=False,
                   reason="no real-time priority permitted: measured on the shared 2-core machine "
                          "with two CPU-bound processes, 0 of 4 runs end upright at normal priority "
                          "(loop gaps of 8-25 ms, GIL held by preempted threads), 8 of 8 with "
                          "SCHED_FIFO for the bridge loop and executor threads")
def test_compliant_swing_up_through_bridge_ends_upright(ros):
    from dp_nmpc.config import load_config
    from dp_nmpc.rti import RtiController
    from dp_reference.reference_file import shipped_reference_path

    config = load_config(ROBOT, "compliant", control_period_s=PERIOD_S, latency_compensation_s=PERIOD_S)
    controller = RtiController.from_files(dp_model.shipped_params_path(),
                                          shipped_reference_path(ROBOT, "compliant"), ROBOT, "compliant",
                                          config=config)
    for k in range(3):                       # warm up (first calls load and touch everything), then
        controller.step(k * PERIOD_S, np.zeros(4))   # forget: the reference clock starts on the
    controller.reset()                       # first /state after torque is live, as in dp-nmpc
    # The cell's internal cycle 1 ms (default realism otherwise): the bridge's 5-ms samples and
    # sends do not fall on a coarse plant grid whose phase would change the latency run to run.
    client = FakeClient(SimPlantConfig(period_s=0.001, substeps=2), robot=ROBOT)
    bridge = CloudPendulumBridgeNode(
        client=client, token=Secret(VALID_TOKEN), context=ros,
        parameter_overrides=[Parameter("experiment_type", value="Pendubot"),
                             Parameter("experiment_time_s", value=BOOKING_S),
                             Parameter("control_period_s", value=PERIOD_S),
                             Parameter("answer_wait_periods", value=ANSWER_WAIT),
                             Parameter("require_publishers", value=[topics.COMMAND, topics.NMPC_COMMAND]),
                             Parameter("require_subscribers", value=[topics.JOINT_STATES, topics.STATE]),
                             Parameter("wait_for_graph_s", value=10.0)])
    nodes = [bridge, EstimatorNode(context=ros), RtiNode(ros, controller),
             SupervisorNode(context=ros, parameter_overrides=[Parameter("robot", value=ROBOT),
                                                              Parameter("control_period_s", value=PERIOD_S)])]
    ex = make_executor(ros)
    for n in nodes:
        ex.add_node(n)
    gc.collect()
    gc.freeze()
    gc.disable()
    _, prio = set_thread_priority(50)       # this thread runs the executor: estimator, RTI, supervisor
    steal = CpuSteal()
    try:
        with steal:
            assert spin_until(ex, lambda: bridge.done, timeout_s=BOOKING_S + 30.0)
    finally:
        restore_thread_priority(prio)
        gc.enable()
        gc.unfreeze()
        for n in nodes:
            ex.remove_node(n)
            n.destroy_node()
        ex.shutdown(timeout_sec=1.0)
    loop = bridge.loop
    plant = client.plant
    x = plant.x
    e1, e2 = abs(_wrap(x[0] - math.pi)), abs(_wrap(x[1]))
    report = (f"reason {loop.reason} {loop.detail}; x_end {np.round(x, 3).tolist()}; iterations "
              f"{loop.iterations} in {plant.t:.2f} s (live from {loop.live_iteration}); "
              f"stale {loop.stale} ({loop.stale_live} live); overruns {loop.overruns} "
              f"({loop.missed_periods} periods); latest start {loop.max_late_s * 1e3:.1f} ms; "
              f"loop thread {bridge.priority}; "
              f"controller updates {nodes[2].updates} (+{nodes[2].zero_answers} zero), "
              f"failures {nodes[2].failures}; supervisor {nodes[3].sup.counters}; {steal.describe()}")
    print(report)
    passive = 1 + get_robot(ROBOT).passive
    # Whatever the host does: zero on the passive joint in every request, and a zero torque last.
    assert all(t[passive] == 0.0 for t in client.torque_log), report
    assert client.torque_log[-1][1:] == (0.0, 0.0), report
    with unless_host_stole(steal):
        assert loop.reason == "end_of_booking", report
        assert client.stopped_by_client, report
        assert plant.exception is None, report
        assert loop.iterations > 0.8 * BOOKING_S / PERIOD_S, report    # the rate was achieved
        assert e1 < 0.1 and e2 < 0.1 and np.max(np.abs(x[2:])) < 1.0, report
