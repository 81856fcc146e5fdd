"""Fault injection on the dp-safety-supervisor node, in-process, time driven by /clock.

Each test asserts what reaches /command. The supervisor runs with use_sim_time; the test
publishes /clock, /state and /nmpc/command and waits on what comes back (never a fixed sleep).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import rclpy
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger

from dp_hardware_bridge.supervisor_node import SupervisorNode
from dp_msgs_py import arrays_to_joint_state, command_to_joint_state, qos, seconds_to_time, topics
from dp_msgs_py.conversions import time_to_seconds
from dp_msgs_py.runtime import make_executor, spin_until

pytestmark = pytest.mark.ros

P = 0.0025
T0 = 10.0
WAIT_S = 5.0


class Harness:
    """Plays plant + estimator + NMPC around one SupervisorNode."""

    def __init__(self, ctx, **params) -> None:
        overrides = [Parameter("use_sim_time", value=True)]
        overrides += [Parameter(k, value=v) for k, v in params.items()]
        self.sup_node = SupervisorNode(context=ctx, parameter_overrides=overrides)
        self.node = rclpy.create_node("harness", context=ctx)
        self.commands: list[tuple[float, np.ndarray]] = []
        self.status: list[dict] = []
        self._clock = self.node.create_publisher(Clock, topics.CLOCK, qos.CLOCK)
        self._state = self.node.create_publisher(JointState, topics.STATE, qos.CONTROL)
        self._nmpc = self.node.create_publisher(JointState, topics.NMPC_COMMAND, qos.CONTROL)
        self.node.create_subscription(JointState, topics.COMMAND, self._on_command, qos.CONTROL)
        self.node.create_subscription(String, topics.SAFETY_STATUS,
                                      lambda m: self.status.append(json.loads(m.data)), qos.RELIABLE)
        self.reset_client = self.node.create_client(Trigger, "/safety_supervisor/reset")
        self.ex = make_executor(ctx)
        self.ex.add_node(self.sup_node)
        self.ex.add_node(self.node)
        assert spin_until(self.ex, lambda: all(p.get_subscription_count() > 0 for p in
                                               (self._clock, self._state, self._nmpc)), WAIT_S)
        assert spin_until(self.ex, lambda: self.sup_node.count_subscribers(topics.COMMAND) > 0
                          and self.reset_client.service_is_ready(), WAIT_S)
        self.t = 0.0
        self.clock(T0)

    @property
    def sup(self):
        return self.sup_node.sup

    def _on_command(self, msg: JointState) -> None:
        self.commands.append((time_to_seconds(msg.header.stamp), np.asarray(msg.effort, dtype=float)))

    def clock(self, t: float) -> None:
        self.t = t
        ns = int(round(t * 1e9))
        self._clock.publish(Clock(clock=seconds_to_time(t)))
        assert spin_until(self.ex, lambda: self.sup_node.get_clock().now().nanoseconds == ns, WAIT_S)

    def state(self, t: float, dq=(0.0, 0.0), q=(0.0, 0.0)) -> None:
        n = self.sup.counters["states"]
        self._state.publish(arrays_to_joint_state(t, q, dq, [0.0, 0.0]))
        assert spin_until(self.ex, lambda: self.sup.counters["states"] > n, WAIT_S)

    def command(self, stamp: float, tau) -> tuple[float, np.ndarray]:
        """Publish an NMPC command; return the /command answering it."""
        n = len(self.commands)
        self._nmpc.publish(command_to_joint_state(stamp, tau))
        assert spin_until(self.ex, lambda: any(abs(s - stamp) < 1e-9 for s, _ in self.commands[n:]),
                          WAIT_S), "no /command answered the NMPC command"
        return [c for c in self.commands[n:] if abs(c[0] - stamp) < 1e-9][-1]

    def step(self, tau, dq=(0.0, 0.0)) -> np.ndarray:
        """One lock-step control period: clock, state, NMPC command -> torque on /command."""
        t = self.t + P
        self.clock(t)
        self.state(t, dq)
        return self.command(t, tau)[1]

    def call_reset(self) -> Trigger.Response:
        fut = self.reset_client.call_async(Trigger.Request())
        assert spin_until(self.ex, fut.done, WAIT_S)
        return fut.result()

    def wait_status(self, pred) -> dict:
        assert spin_until(self.ex, lambda: any(pred(s) for s in self.status), WAIT_S), self.status[-3:]
        return [s for s in self.status if pred(s)][-1]

    def close(self) -> None:
        self.ex.shutdown(timeout_sec=1.0)
        self.sup_node.destroy_node()
        self.node.destroy_node()


@pytest.fixture
def harness(ros):
    made: list[Harness] = []

    def make(**params) -> Harness:
        made.append(Harness(ros, **params))
        return made[-1]

    yield make
    for h in made:
        h.close()


def test_forwards_valid_commands_with_their_stamp(harness):
    h = harness()
    for _ in range(3):
        np.testing.assert_allclose(h.step([0.0, 0.1]), [0.0, 0.1])
    assert h.commands[-1][0] == pytest.approx(h.t)
    h.wait_status(lambda s: s["state"] == "ok" and s["counters"]["forwarded"] == 3)


def test_nmpc_silent_zero_within_two_periods(harness):
    h = harness()
    h.step([0.0, 0.1])
    t_last, t_state = h.t, h.t
    n = len(h.commands)
    h.clock(t_last + P)
    h.clock(t_last + 2 * P)                 # NMPC silent for 2 control periods
    assert spin_until(h.ex, lambda: any(np.all(c[1] == 0) for c in h.commands[n:]), WAIT_S)
    assert h.sup_node.get_clock().now().nanoseconds <= int(round((t_last + 2 * P) * 1e9))
    stamp, tau = [c for c in h.commands[n:] if np.all(c[1] == 0)][0]
    assert stamp == pytest.approx(t_state)  # watchdog zero carries the latest /state stamp
    h.wait_status(lambda s: s["reason"] == "nmpc_silent")


def test_stale_state_zero(harness):
    h = harness()
    h.step([0.0, 0.1])
    t_state = h.t
    h.clock(t_state + 3.5 * P)              # state now older than 3 periods
    stamp, tau = h.command(t_state, [0.0, 0.1])
    np.testing.assert_array_equal(tau, [0.0, 0.0])
    assert stamp == pytest.approx(t_state)
    h.wait_status(lambda s: s["reason"] == "stale_state")


def test_stale_command_zero(harness):
    h = harness()
    h.step([0.0, 0.1])
    old = h.t
    for _ in range(4):
        h.clock(h.t + P)
        h.state(h.t)
    _, tau = h.command(old, [0.0, 0.1])     # answers a state 4 periods old
    np.testing.assert_array_equal(tau, [0.0, 0.0])
    assert h.sup.counters["stale_command"] == 1


def test_nan_command_zero(harness):
    h = harness()
    h.step([0.0, 0.1])
    np.testing.assert_array_equal(h.step([0.0, math.nan]), [0.0, 0.0])
    h.wait_status(lambda s: s["reason"] == "nan_command" and s["counters"]["nan_command"] == 1)
    np.testing.assert_allclose(h.step([0.0, 0.05]), [0.0, 0.05])


def test_over_limit_clipped_and_counted(harness):
    h = harness()                            # acrobot: elbow active, 0.13 N m
    np.testing.assert_allclose(h.step([0.0, 0.4]), [0.0, 0.13])
    np.testing.assert_allclose(h.step([0.0, -0.2]), [0.0, -0.13])
    h.wait_status(lambda s: s["counters"]["clipped"] == 2 and s["state"] == "limited")


def test_passive_torque_zeroed_without_assist(harness):
    h = harness()
    np.testing.assert_allclose(h.step([0.003, 0.1]), [0.0, 0.1])
    h.wait_status(lambda s: s["reason"] == "passive_zeroed" and s["counters"]["passive_zeroed"] == 1)


def test_assist_only_with_parameter(harness):
    h = harness(robot="pendubot", allow_passive_assist=True)   # elbow passive
    np.testing.assert_allclose(h.step([0.1, 0.004]), [0.1, 0.004])
    np.testing.assert_allclose(h.step([0.1, -0.02]), [0.1, -0.005])
    h.wait_status(lambda s: s["counters"]["passive_clipped"] == 1 and s["allow_passive_assist"])


def test_velocity_trip_latches_until_reset(harness):
    h = harness()
    np.testing.assert_allclose(h.step([0.0, 0.1]), [0.0, 0.1])
    n = len(h.commands)
    h.clock(h.t + P)
    h.state(h.t, dq=(3.0, 46.0))            # over the 45 rad/s trip limit
    assert spin_until(h.ex, lambda: len(h.commands) > n, WAIT_S)
    np.testing.assert_array_equal(h.commands[n][1], [0.0, 0.0])   # zero at once, before any command
    h.wait_status(lambda s: s["state"] == "tripped")
    for _ in range(3):                      # slow again, NMPC keeps commanding: still zero
        np.testing.assert_array_equal(h.step([0.0, 0.1], dq=(0.0, 5.0)), [0.0, 0.0])
    resp = h.call_reset()
    assert resp.success, resp.message
    np.testing.assert_allclose(h.step([0.0, 0.1]), [0.0, 0.1])
    h.wait_status(lambda s: s["state"] == "ok" and s["counters"]["trips"] == 1)


def test_shutdown_publishes_zero(harness):
    h = harness()
    h.step([0.0, 0.1])
    n = len(h.commands)
    h.sup_node.on_shutdown()
    assert spin_until(h.ex, lambda: len(h.commands) > n, WAIT_S)
    np.testing.assert_array_equal(h.commands[-1][1], [0.0, 0.0])


def test_limits_change_live_through_a_parameter_client(harness):
    """``set_parameters`` (what ``ros2 param set`` sends): an accepted torque limit clips the
    next /command; read-only, out-of-range and inconsistent changes are refused and change
    nothing."""
    from rclpy.parameter_client import AsyncParameterClient

    h = harness()
    client = AsyncParameterClient(h.node, "safety_supervisor")
    assert spin_until(h.ex, client.services_are_ready, WAIT_S)

    def set_(name, value):
        fut = client.set_parameters([Parameter(name, value=value)])
        assert spin_until(h.ex, fut.done, WAIT_S)
        return fut.result().results[0]

    np.testing.assert_allclose(h.step([0.0, 0.12]), [0.0, 0.12])
    r = set_("torque_limit_nm", 0.05)
    assert r.successful, r.reason
    np.testing.assert_allclose(h.step([0.0, 0.12]), [0.0, 0.05])
    for name, value, why in (("robot", "pendubot", "read-only"),
                             ("control_period_s", 0.01, "read-only"),
                             ("torque_limit_nm", -0.1, "out of range"),
                             ("trip_velocity_rad_s", 30.0, "soft_velocity_rad_s <= trip_velocity_rad_s")):
        r = set_(name, value)
        assert not r.successful and why in r.reason, (name, r.reason)
    assert h.sup.config.robot == "acrobot" and h.sup.config.trip_velocity_rad_s == 45.0
    np.testing.assert_allclose(h.step([0.0, 0.12]), [0.0, 0.05])
    assert h.sup_node.get_parameter("torque_limit_nm").value == 0.05
