"""ROS parameters from the schema, seen through an rclpy parameter client (as ``ros2 param``
would use them): descriptors, refused changes leave value and behaviour, accepted ones act."""

from __future__ import annotations

import math

import pytest
import rclpy
from rcl_interfaces.msg import ParameterType
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.parameter_client import AsyncParameterClient
from sensor_msgs.msg import JointState

from dp_estimator import EstimatorConfig
from dp_estimator.node import EstimatorNode
from dp_msgs_py import arrays_to_joint_state, qos, topics
from dp_msgs_py.runtime import declare_dataclass, make_executor, spin_until
from dp_nmpc.node import NmpcNode

pytestmark = pytest.mark.ros

WAIT_S = 5.0


class Graph:
    """One node under test, a client node with an ``AsyncParameterClient``, one executor."""

    def __init__(self, ctx, node) -> None:
        self.node = node
        self.client_node = rclpy.create_node("param_client", context=ctx)
        self.ex = make_executor(ctx)
        self.ex.add_node(node)
        self.ex.add_node(self.client_node)
        self.params = AsyncParameterClient(self.client_node, node.get_name())
        assert spin_until(self.ex, self.params.services_are_ready, WAIT_S)

    def call(self, fut):
        assert spin_until(self.ex, fut.done, WAIT_S)
        return fut.result()

    def describe(self, name: str):
        return self.call(self.params.describe_parameters([name])).descriptors[0]

    def get(self, name: str):
        return parameter_value_to_python(self.call(self.params.get_parameters([name])).values[0])

    def set(self, name: str, value):
        return self.call(self.params.set_parameters([Parameter(name, value=value)])).results[0]

    def close(self) -> None:
        self.ex.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self.client_node.destroy_node()


@pytest.fixture
def graph(ros):
    made: list[Graph] = []

    def make(node) -> Graph:
        made.append(Graph(ros, node))
        return made[-1]

    yield make
    for g in made:
        g.close()


def test_estimator_descriptors_come_from_the_schema(ros, graph):
    g = graph(EstimatorNode(context=ros))
    d = g.describe("gate_sigma")
    assert d.type == ParameterType.PARAMETER_DOUBLE and not d.read_only and not d.dynamic_typing
    assert "SDs are not trusted" in d.description and "[SD]" in d.description
    assert d.floating_point_range[0].from_value == 0.0 and math.isinf(d.floating_point_range[0].to_value)
    d = g.describe("median_window")
    assert d.type == ParameterType.PARAMETER_INTEGER and d.read_only
    assert d.integer_range[0].from_value == 1
    d = g.describe("sigma_acc_rad_s2")
    assert d.type == ParameterType.PARAMETER_DOUBLE_ARRAY and "rad/s^2" in d.description
    d = g.describe("method")
    assert d.read_only and "fused, kinematic, kalman, seed" in d.additional_constraints
    assert g.get("gate_sigma") == 8.0 and g.get("max_gated") == 3


def test_estimator_refused_changes_leave_value_and_behaviour(ros, graph):
    g = graph(EstimatorNode(context=ros))
    est = g.node.estimator
    for name, value, why in (("method", "seed", "read-only"),
                             ("gate_sigma", -1.0, "out of range"),
                             ("gate_sigma", "wide", "Wrong parameter type"),
                             ("max_gated", 2.5, "Wrong parameter type"),
                             ("sigma_acc_rad_s2", [1.0], "expected 2 values"),
                             ("torque_source", "guess", "expected one of")):
        before = g.get(name)
        r = g.set(name, value)
        assert not r.successful and why in r.reason, (name, r.reason)
        assert g.get(name) == before
    assert est.config.method == "kalman" and est.config.gate_sigma == 8.0
    assert est.config.sigma_acc_rad_s2 == EstimatorConfig().sigma_acc_rad_s2
    assert g.node._torque_source == "effort"


def test_estimator_accepted_change_takes_effect_on_state(ros, graph):
    """max_abs_velocity_rad_s lowered live: the same sample is then rejected (no /state)."""
    g = graph(EstimatorNode(context=ros))
    got: list[JointState] = []
    pub = g.client_node.create_publisher(JointState, topics.JOINT_STATES, qos.CONTROL)
    g.client_node.create_subscription(JointState, topics.STATE, got.append, qos.CONTROL)
    assert spin_until(g.ex, lambda: pub.get_subscription_count() > 0
                      and g.node.count_subscribers(topics.STATE) > 0, WAIT_S)

    def sample(t: float) -> bool:
        n, rej = len(got), g.node.estimator.counters.rejected
        pub.publish(arrays_to_joint_state(t, [0.0, 0.0], [5.0, 0.0], [0.0, 0.0]))
        assert spin_until(g.ex, lambda: len(got) > n or g.node.estimator.counters.rejected > rej, WAIT_S)
        return len(got) > n

    assert sample(1.0)
    r = g.set("max_abs_velocity_rad_s", 1.0)
    assert r.successful, r.reason
    assert g.get("max_abs_velocity_rad_s") == 1.0
    assert g.node.estimator.config.max_abs_velocity_rad_s == 1.0
    assert not sample(1.0025)
    assert g.set("torque_source", "command").successful and g.node._torque_source == "command"


def test_nmpc_json_parameters_are_read_only_and_validated(ros, graph):
    g = graph(NmpcNode(context=ros))
    d = g.describe("config_overrides")
    assert d.read_only and "NmpcConfig" in d.description
    r = g.set("config_overrides", '{"horizon": 30}')
    assert not r.successful and "read-only" in r.reason
    assert g.get("config_overrides") == "{}" and g.node.nmpc_config.horizon == 18
    with pytest.raises(ValueError, match="config_overrides"):
        NmpcNode(context=ros, parameter_overrides=[Parameter("config_overrides", value="[1, 2]")])


def test_declare_rejects_out_of_range_override_naming_node_and_field(ros):
    from dp_hardware_bridge.supervisor import SupervisorConfig

    node = rclpy.create_node("sup_bad", context=ros,
                             parameter_overrides=[Parameter("torque_limit_nm", value=-1.0)])
    try:
        with pytest.raises(ValueError, match="sup_bad: parameter 'torque_limit_nm'"):
            declare_dataclass(node, SupervisorConfig)
    finally:
        node.destroy_node()
