"""NmpcNode in-process: refuses mismatched references, answers /state in lock-step when accepted."""

from __future__ import annotations

import json

import numpy as np
import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String
from trajectory_msgs.msg import JointTrajectory

import dp_model
from dp_msgs_py import (
    arrays_to_joint_state,
    joint_state_to_arrays,
    msg_to_diagnostics,
    qos,
    reference_to_trajectory,
    time_to_ns,
    topics,
)
from dp_msgs_py.runtime import make_executor, spin_until
from dp_nmpc.node import NmpcNode
from dp_reference.reference_file import load_shipped_reference

pytestmark = pytest.mark.ros


class Harness(Node):
    """Publishes a reference (+ info) and states, collects what the NMPC publishes."""

    def __init__(self, ctx, info: dict) -> None:
        super().__init__("harness", context=ctx)
        ref = load_shipped_reference("pendubot", "compliant")
        self.ref_pub = self.create_publisher(JointTrajectory, topics.REFERENCE, qos.LATCHED)
        self.info_pub = self.create_publisher(String, topics.REFERENCE_INFO, qos.LATCHED)
        self.state_pub = self.create_publisher(JointState, topics.STATE, qos.CONTROL)
        self.commands: list[JointState] = []
        self.diags: list[Float64MultiArray] = []
        self.create_subscription(JointState, topics.NMPC_COMMAND, self.commands.append, qos.CONTROL)
        self.create_subscription(Float64MultiArray, topics.NMPC_DIAGNOSTICS, self.diags.append, qos.RELIABLE)
        self.ref_pub.publish(reference_to_trajectory(ref.X, ref.U, ref.dt))
        self.info_pub.publish(String(data=json.dumps({**ref.summary(), **info})))


def _graph(ctx, info: dict, **params):
    node = NmpcNode(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
    h = Harness(ctx, info)
    ex = make_executor(ctx)
    ex.add_node(node)
    ex.add_node(h)
    return node, h, ex


def _teardown(ex, *nodes):
    for n in nodes:
        if hasattr(n, "on_shutdown"):
            n.on_shutdown()
        ex.remove_node(n)
        n.destroy_node()
    ex.shutdown(timeout_sec=1.0)


@pytest.mark.parametrize("info,field", [
    ({"params_sha256": "0" * 64}, "params_sha256"),
    ({"robot": "acrobot"}, "robot"),
    ({"mode": "assisted"}, "mode"),
])
def test_refuses_mismatched_reference_and_publishes_nothing(ros, capfd, info, field):
    node, h, ex = _graph(ros, info, robot="pendubot", mode="compliant")
    try:
        assert spin_until(ex, lambda: node.refused is not None, timeout_s=10.0)
        assert f"field '{field}'" in node.refused
        for k in range(20):
            h.state_pub.publish(arrays_to_joint_state(k * 0.0025, [0.0, 0.0], [0.0, 0.0]))
            spin_until(ex, lambda: False, timeout_s=0.01)
        assert node.controller is None
        assert h.commands == [] and h.diags == []
        assert h.count_subscribers(topics.NMPC_COMMAND) >= 0  # graph still alive
    finally:
        _teardown(ex, node, h)
    err = capfd.readouterr().err
    assert "refusing the reference" in err and f"field '{field}'" in err


def test_refuses_reference_for_other_params_file(ros, tmp_path):
    other = dp_model.load_shipped().scaled(P1=1.05)
    path = dp_model.save_params(tmp_path / "other.yaml", other)
    node, h, ex = _graph(ros, {}, robot="pendubot", mode="compliant", params_file=str(path))
    try:
        assert spin_until(ex, lambda: node.refused is not None, timeout_s=10.0)
        assert "params_sha256" in node.refused and "another model" in node.refused
    finally:
        _teardown(ex, node, h)


def test_answers_each_state_with_its_stamp(ros):
    node, h, ex = _graph(ros, {}, robot="pendubot", mode="compliant")
    try:
        assert spin_until(ex, lambda: node.controller is not None or node.refused, timeout_s=120.0)
        assert node.refused is None
        for k in range(1, 41):
            stamp = k * 0.0025
            h.state_pub.publish(arrays_to_joint_state(stamp, [0.0, 0.0], [0.0, 0.0]))
            assert spin_until(ex, lambda k=k: len(h.diags) >= k, timeout_s=5.0)
        assert len(h.commands) == 40
        stamps = [time_to_ns(c.header.stamp) for c in h.commands]
        assert stamps == [round(k * 0.0025 * 1e9) for k in range(1, 41)]
        u = np.array([joint_state_to_arrays(c)[3] for c in h.commands])
        assert np.all(u[:, 1] == 0.0) and np.abs(u[:, 0]).max() > 0.0   # pendubot: shoulder only
        d = [msg_to_diagnostics(m) for m in h.diags]
        assert all(x["status"] == 0 for x in d)
        assert d[0]["state_stamp_s"] == pytest.approx(0.0025)
        assert all(x["solve_time_s"] >= x["feedback_time_s"] > 0 for x in d)
        assert d[-1]["ref_index"] == 4          # 39 periods of 2.5 ms = 97.5 ms: node floor(4.9)
        assert [x["tau1_nm"] for x in d] == pytest.approx(u[:, 0].tolist())
    finally:
        _teardown(ex, node, h)


def test_startup_fits_the_raw_positions_of_each_state(ros):
    """With the startup identification on, each /state's raw sample (/joint_states, same stamp)
    gives the fit its positions (/state's are the estimator's, filtered through its model); a
    /state without one falls back to its own."""
    node, h, ex = _graph(ros, {}, robot="pendubot", mode="compliant", recovery=True)
    raw_pub = h.create_publisher(JointState, topics.JOINT_STATES, qos.CONTROL)
    try:
        assert spin_until(ex, lambda: node.controller is not None or node.refused, timeout_s=120.0)
        assert node.refused is None and hasattr(node.controller, "observe_position")
        want = []
        for k in range(1, 21):
            stamp, raw = k * 0.0025, np.array([0.001 * k, -0.002 * k])
            if k != 7:
                raw_pub.publish(arrays_to_joint_state(stamp, raw, [0.0, 0.0]))
                spin_until(ex, lambda: False, timeout_s=0.005)
            h.state_pub.publish(arrays_to_joint_state(stamp, raw + 0.05, [0.0, 0.0]))
            want.append(raw + 0.05 if k == 7 else raw)
            assert spin_until(ex, lambda k=k: len(h.diags) >= k, timeout_s=5.0)
        np.testing.assert_allclose(np.array(node.controller._log_q), np.array(want), atol=1e-12)
    finally:
        _teardown(ex, node, h)
