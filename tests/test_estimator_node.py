"""dp-estimator node in-process: /joint_states + /command -> /state with the input stamp."""

from __future__ import annotations

import math

import numpy as np
import pytest
import rclpy
from sensor_msgs.msg import JointState

from dp_estimator.node import EstimatorNode
from dp_msgs_py import arrays_to_joint_state, command_to_joint_state, qos, topics
from dp_msgs_py.conversions import time_to_ns
from dp_msgs_py.runtime import make_executor, spin_until

pytestmark = pytest.mark.ros


def test_state_keeps_input_stamp_unwraps_and_carries_torque(ros):
    est = EstimatorNode(context=ros)
    h = rclpy.create_node("harness", context=ros)
    got: list[JointState] = []
    pub_js = h.create_publisher(JointState, topics.JOINT_STATES, qos.CONTROL)
    pub_cmd = h.create_publisher(JointState, topics.COMMAND, qos.CONTROL)
    h.create_subscription(JointState, topics.STATE, got.append, qos.CONTROL)
    ex = make_executor(ros)
    ex.add_node(est)
    ex.add_node(h)
    try:
        assert spin_until(ex, lambda: pub_js.get_subscription_count() > 0
                          and pub_cmd.get_subscription_count() > 0
                          and est.count_subscribers(topics.STATE) > 0, 5.0)
        w = 30.0                                       # rad/s on the shoulder: wraps every ~0.2 s
        tau = np.array([0.0, 0.02])
        for k in range(60):
            t = 5.0 + 0.0025 * k
            if k == 1:
                pub_cmd.publish(command_to_joint_state(t, tau))
                assert spin_until(ex, lambda: np.allclose(est._tau, tau), 5.0)
            q_raw = [(w * (t - 5.0) + math.pi) % (2 * math.pi) - math.pi, 0.0]
            n = len(got)
            msg = arrays_to_joint_state(t, q_raw, [w, 0.0], [0.0, 0.0])
            pub_js.publish(msg)
            assert spin_until(ex, lambda n=n: len(got) > n, 5.0)
            out = got[-1]
            assert time_to_ns(out.header.stamp) == time_to_ns(msg.header.stamp)
        assert out.position[0] > math.pi                # continuous, not wrapped
        assert abs(out.position[0] - w * 59 * 0.0025) < 0.05
        np.testing.assert_allclose(out.effort, tau)
        n = len(got)                                    # a NaN sample publishes nothing
        pub_js.publish(arrays_to_joint_state(6.0, [math.nan, 0.0], [0.0, 0.0]))
        assert spin_until(ex, lambda: est.estimator.counters.rejected == 1, 5.0)
        assert len(got) == n
    finally:
        ex.shutdown(timeout_sec=1.0)
        est.destroy_node()
        h.destroy_node()


def test_follows_the_model_adopted_on_controller_model(ros):
    """A latched /controller/model (the NMPC's online identification) replaces the Kalman model;
    a malformed one is logged and ignored."""
    import json

    from std_msgs.msg import String

    import dp_model

    est = EstimatorNode(context=ros)
    h = rclpy.create_node("harness_model", context=ros)
    pub = h.create_publisher(String, topics.CONTROLLER_MODEL, qos.LATCHED)
    ex = make_executor(ros)
    ex.add_node(est)
    ex.add_node(h)
    new = dp_model.load_shipped().scaled(P1=1.1, P4=0.9)
    try:
        assert spin_until(ex, lambda: pub.get_subscription_count() > 0, 5.0)
        pub.publish(String(data="{not json"))
        spin_until(ex, lambda: False, 0.3)
        np.testing.assert_allclose(est.estimator._p, dp_model.load_shipped().to_vector())
        pub.publish(String(data=json.dumps({"t": 1.0, "params": new.values(), "source": "test"})))
        assert spin_until(ex, lambda: np.allclose(est.estimator._p, new.to_vector()), 5.0)
        assert est.estimator.measurement_delay_samples == 0
        # the startup identification's message also times the samples (decision 0028); a bad
        # delay leaves model and timing as they were
        pub.publish(String(data=json.dumps({"t": 2.0, "params": new.values(), "source": "startup",
                                            "measurement_delay_samples": -3})))
        spin_until(ex, lambda: False, 0.3)
        assert est.estimator.measurement_delay_samples == 0
        pub.publish(String(data=json.dumps({"t": 3.0, "params": new.values(), "source": "startup",
                                            "measurement_delay_samples": 2})))
        assert spin_until(ex, lambda: est.estimator.measurement_delay_samples == 2, 5.0)
    finally:
        ex.shutdown(timeout_sec=1.0)
        est.destroy_node()
        h.destroy_node()
