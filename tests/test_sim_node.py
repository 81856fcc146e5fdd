"""SimPlantNode in-process: the lock-step protocol, model fidelity, determinism, deadlines."""

from __future__ import annotations

import json
from contextlib import contextmanager

import numpy as np
import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import String

import dp_model
from dp_hardware_bridge.sim_node import SimPlantNode
from dp_msgs_py import qos, topics
from dp_msgs_py.conversions import command_to_joint_state, joint_state_to_arrays, time_to_ns
from dp_msgs_py.runtime import make_executor, spin_until

pytestmark = pytest.mark.ros

IDEAL = dict(quantisation_rad=0.0, velocity_noise_rad_s=0.0, velocity_lag_s=0.0, measurement_latency_steps=0,
             command_latency_steps=0, jitter_s=0.0, wrap_positions=False)


class Responder(Node):
    """Answers each /joint_states with a zero /command carrying the same stamp (at most max_answers)."""

    def __init__(self, context, max_answers: int = 10**9) -> None:
        super().__init__("responder", context=context)
        self.max_answers = max_answers
        self.answers = 0
        self.samples: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self.clock_ns: list[int] = []
        self.events: list[dict] = []
        self._pub = self.create_publisher(JointState, topics.COMMAND, qos.CONTROL)
        self.create_subscription(JointState, topics.JOINT_STATES, self._on_sample, qos.CONTROL)
        self.create_subscription(ClockMsg, topics.CLOCK, lambda m: self.clock_ns.append(time_to_ns(m.clock)),
                                 qos.CLOCK)
        self.create_subscription(String, topics.PLANT_EVENTS,
                                 lambda m: self.events.append(json.loads(m.data)), qos.RELIABLE)

    def _on_sample(self, msg: JointState) -> None:
        _, q, dq, eff = joint_state_to_arrays(msg)
        self.samples[time_to_ns(msg.header.stamp)] = (q, dq, eff)
        if self.answers < self.max_answers:
            self.answers += 1
            self._pub.publish(command_to_joint_state(msg.header.stamp, [0.0, 0.0]))

    def sequence(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Stamps (n,) ns, q (n, 2), dq (n, 2), effort (n, 2) in stamp order."""
        ks = sorted(self.samples)
        return (np.array(ks), *(np.array([self.samples[k][i] for k in ks]) for i in range(3)))


def plant_node(ctx, **params) -> SimPlantNode:
    overrides = [Parameter(k, value=v) for k, v in params.items()]
    return SimPlantNode(context=ctx, parameter_overrides=overrides)


@contextmanager
def graph(ctx, *nodes: Node):
    ex = make_executor(ctx)
    for n in nodes:
        ex.add_node(n)
    try:
        yield ex
    finally:
        for n in nodes:
            ex.remove_node(n)
            n.destroy_node()
        ex.shutdown(timeout_sec=1.0)


def lockstep_run(ctx, n: int, **params) -> tuple[SimPlantNode, Responder]:
    """Plant + responder until the plant reaches n periods (duration_s), then torn down."""
    plant = plant_node(ctx, duration_s=n * 0.0025, **params)
    resp = Responder(ctx)
    with graph(ctx, plant, resp) as ex:
        assert spin_until(ex, lambda: plant.done and plant.stamp_ns in resp.samples, timeout_s=30.0)
        spin_until(ex, lambda: any(e["kind"] == "end" for e in resp.events), timeout_s=1.0)
    return plant, resp


def test_zero_command_reproduces_rollout(ros):
    x0 = [1.2, -0.4, 0.5, -1.0]
    n = 200
    plant, resp = lockstep_run(ros, n, initial_state=x0, **IDEAL)
    stamps, q, dq, eff = resp.sequence()
    ref = dp_model.rollout(x0, np.zeros((n, 2)), 0.0025, dp_model.load_shipped(), substeps=5)
    np.testing.assert_array_equal(stamps, 2500000 * np.arange(n + 1))
    assert np.abs(q - ref[:, :2]).max() < 1e-9 and np.abs(dq - ref[:, 2:]).max() < 1e-9
    assert np.all(eff == 0.0)
    assert plant.samples == n + 1 and plant.missed_deadlines == 0 and plant.plant.k == n
    assert set(stamps) <= set(resp.clock_ns)       # every sample had its /clock
    end = [e for e in resp.events if e["kind"] == "end"]
    assert end and end[0]["reason"] == "duration"


def test_two_lockstep_runs_identical(ros):
    realistic = dict(initial_state=[2.5, 0.3, 0.0, 0.0], seed=7, jitter_s=1e-4, measurement_latency_steps=1)
    _, a = lockstep_run(ros, 150, **realistic)
    _, b = lockstep_run(ros, 150, **realistic)
    for x, y in zip(a.sequence(), b.sequence(), strict=True):
        np.testing.assert_array_equal(x, y)
    assert len(a.samples) > 140 and np.any(np.diff(a.sequence()[0]) != 2500000)   # jitter
    # and the realism is on: quantised, wrapped, noisy
    _, q, dq, _ = a.sequence()
    assert np.abs(q / (2 * np.pi / 65536) - np.round(q / (2 * np.pi / 65536))).max() < 1e-6
    _, c = lockstep_run(ros, 150, **{**realistic, "seed": 8})
    assert not np.array_equal(c.sequence()[2], dq)


def test_missing_responder_counts_missed_deadlines(ros):
    plant = plant_node(ros, lockstep_timeout_s=0.05, startup_republish_s=0.02, **IDEAL,
                       initial_state=[1.0, 0.0, 0.0, 0.0])
    resp = Responder(ros, max_answers=3)
    with graph(ros, plant, resp) as ex:
        assert spin_until(ex, lambda: plant.missed_deadlines >= 3, timeout_s=10.0)
        assert spin_until(ex, lambda: sum(e["kind"] == "missed_deadline" for e in resp.events) >= 3,
                          timeout_s=2.0)
    assert resp.answers == 3
    # every answer and every miss advanced exactly one period
    assert plant.plant.k == 3 + plant.missed_deadlines
    assert plant.samples == plant.plant.k + 1


def test_startup_republishes_sample_zero_without_advancing(ros):
    plant = plant_node(ros, startup_republish_s=0.02, lockstep_timeout_s=0.05, **IDEAL)
    with graph(ros, plant) as ex:
        spin_until(ex, lambda: plant.publishes >= 6, timeout_s=2.0)
    assert plant.publishes >= 6 and plant.samples == 1
    assert plant.plant.k == 0 and plant.plant.t == 0.0 and plant.missed_deadlines == 0


def test_stale_command_does_not_advance(ros):
    plant = plant_node(ros, **IDEAL)
    pub_node = Node("commander", context=ros)
    pub = pub_node.create_publisher(JointState, topics.COMMAND, qos.CONTROL)
    with graph(ros, plant, pub_node) as ex:
        assert spin_until(ex, lambda: pub.get_subscription_count() > 0, timeout_s=5.0)
        pub.publish(command_to_joint_state(0.0, [0.0, 0.0]))
        assert spin_until(ex, lambda: plant.plant.k == 1, timeout_s=5.0)
        pub.publish(command_to_joint_state(0.0, [0.0, 0.0]))   # answers sample 0 again: stale
        assert spin_until(ex, lambda: plant.stale_commands == 1, timeout_s=5.0)
        assert plant.plant.k == 1
        pub.publish(command_to_joint_state(0.0025, [0.0, 0.01]))
        assert spin_until(ex, lambda: plant.plant.k == 2, timeout_s=5.0)


def test_exception_ends_the_run(ros):
    plant = plant_node(ros, **IDEAL, initial_state=[3.1, 0.0, 0.0, 30.0])
    resp = Responder(ros)
    with graph(ros, plant, resp) as ex:
        assert spin_until(ex, lambda: plant.done, timeout_s=20.0)
        assert spin_until(ex, lambda: any(e["kind"] == "end" for e in resp.events), timeout_s=2.0)
    exc = [e for e in resp.events if e["kind"] == "exception"]
    assert len(exc) == 1 and exc[0]["reason"] == "velocity" and abs(exc[0]["value"]) > 50
    assert "velocity" in plant.plant.exception


@pytest.mark.realtime
def test_real_time_mode(ros):
    plant = plant_node(ros, lockstep=False, **IDEAL, initial_state=[1.0, 0.0, 0.0, 0.0])
    resp = Responder(ros)
    with graph(ros, plant, resp) as ex:
        assert spin_until(ex, lambda: len(resp.samples) >= 20, timeout_s=5.0)
    stamps = resp.sequence()[0]
    assert np.all(np.diff(stamps) % 2500000 == 0) and np.all(np.diff(stamps) > 0)   # epoch + sim time
    assert stamps[0] > 10**18 and not resp.clock_ns
