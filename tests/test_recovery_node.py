"""NmpcNode with ``recovery: true``: mode transitions on /controller/mode and in diagnostics."""

from __future__ import annotations

import json

import numpy as np
import pytest
from std_msgs.msg import String
from test_nmpc_node import _graph, _teardown

from dp_msgs_py import arrays_to_joint_state, joint_state_to_arrays, msg_to_diagnostics, qos, topics
from dp_msgs_py.runtime import spin_until
from dp_nmpc.recovery import RecoveringController

pytestmark = pytest.mark.ros


def test_node_hosts_recovery_and_publishes_mode(ros):
    node, h, ex = _graph(ros, {}, robot="pendubot", mode="compliant", recovery=True, startup=False,
                         recovery_overrides=json.dumps({"settle_time_s": 0.01}))
    modes: list[dict] = []
    h.create_subscription(String, topics.CONTROLLER_MODE, lambda m: modes.append(json.loads(m.data)),
                          qos.RELIABLE)
    try:
        assert spin_until(ex, lambda: node.controller is not None or node.refused, timeout_s=120.0)
        assert isinstance(node.controller, RecoveringController)
        # far from hanging: BRAKE (damping only); then hanging at rest: SWING_UP
        states = [([2.0, 1.0], [1.0, 0.0])] * 10 + [([0.0, 0.0], [0.0, 0.0])] * 10
        for k, (q, dq) in enumerate(states, start=1):
            h.state_pub.publish(arrays_to_joint_state(k * 0.0025, q, dq))
            assert spin_until(ex, lambda k=k: len(h.diags) >= k, timeout_s=5.0)
        assert spin_until(ex, lambda: len(modes) >= 2, timeout_s=5.0)
        assert [m["to"] for m in modes] == ["BRAKE", "SWING_UP"] and modes[0]["reason"] == "start"
        d = [msg_to_diagnostics(m) for m in h.diags]
        assert [x["mode"] for x in d[:10]] == [2.0] * 10 and d[-1]["mode"] == 0.0
        u = np.array([joint_state_to_arrays(c)[3] for c in h.commands])
        assert np.all(u[:, 1] == 0.0)
        assert np.allclose(u[:10, 0], -0.01)                   # brake: -k dq1, k = 0.01 N m s/rad
    finally:
        _teardown(ex, node, h)


@pytest.mark.ros
def test_node_identifies_the_cell_before_the_first_swing_up(ros):
    """The node's default (startup on, the robot file): the first updates excite the cell with
    the passive torque exactly 0, and report mode IDENTIFY (3) on the diagnostics; /state's
    effort reaches the fit's record (the torque of the command two samples back)."""
    from dp_nmpc.startup import StartupController

    node, h, ex = _graph(ros, {}, robot="pendubot", mode="compliant", recovery=True)
    try:
        assert spin_until(ex, lambda: node.controller is not None or node.refused, timeout_s=120.0)
        assert isinstance(node.controller, StartupController)
        for k in range(1, 21):
            h.state_pub.publish(arrays_to_joint_state(k * 0.0025, [0.0, 0.0], [0.0, 0.0],
                                                      [0.001 * k, 0.0]))
            assert spin_until(ex, lambda k=k: len(h.diags) >= k, timeout_s=5.0)
        t_s, _, e, source = node.controller._record()
        assert source == "effort" and len(t_s) == 18
        np.testing.assert_allclose(e[:, 0], 0.001 * np.arange(3, 21))
        d = [msg_to_diagnostics(m) for m in h.diags]
        assert all(x["mode"] == 3.0 for x in d)
        u = np.array([joint_state_to_arrays(c)[3] for c in h.commands])
        assert np.all(u[:, 1] == 0.0) and np.abs(u[:, 0]).max() > 0.0   # the shoulder is excited
    finally:
        _teardown(ex, node, h)
