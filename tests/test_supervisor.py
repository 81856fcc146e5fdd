"""Unit tests of the pure SafetySupervisor logic (no ROS)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dp_hardware_bridge.supervisor import SafetySupervisor, SupervisorConfig

pytestmark = pytest.mark.unit

P = 0.0025


def _ready(**kw) -> SafetySupervisor:
    sup = SafetySupervisor(SupervisorConfig(**kw))
    sup.on_state(1.0, [0.0, 0.0], [0.0, 0.0], now=1.0)
    return sup


def test_forwards_valid_command():
    sup = _ready()
    np.testing.assert_array_equal(sup.on_command(1.0, [0.0, 0.1], 1.0005), [0.0, 0.1])
    assert sup.status()["state"] == "ok" and sup.counters["forwarded"] == 1


def test_clip_and_passive_rules():
    sup = _ready(robot="pendubot")                       # elbow passive
    np.testing.assert_array_equal(sup.on_command(1.0, [-0.5, 0.0], 1.0), [-0.13, 0.0])
    np.testing.assert_array_equal(sup.on_command(1.0, [0.1, 0.004], 1.0), [0.1, 0.0])
    assert sup.counters["clipped"] == 1 and sup.counters["passive_zeroed"] == 1
    assert sup.status()["reason"] == "passive_zeroed"
    sup = _ready(robot="pendubot", allow_passive_assist=True)
    np.testing.assert_array_equal(sup.on_command(1.0, [0.1, 0.004], 1.0), [0.1, 0.004])
    np.testing.assert_array_equal(sup.on_command(1.0, [0.1, -0.02], 1.0), [0.1, -0.005])
    assert sup.counters["passive_clipped"] == 1
    sup = _ready(torque_limit_nm=0.5)                    # never above the platform limit
    assert sup.on_command(1.0, [0.0, 0.4], 1.0)[1] == pytest.approx(0.15)


@pytest.mark.parametrize("stamp,now,reason", [
    (1.0, 1.0 + 3.5 * P, "stale_state"),
    (math.nan, 1.0, "stale_command"),
    (1.0 - 4 * P, 1.0, "stale_command"),
])
def test_freshness(stamp, now, reason):
    sup = _ready()
    np.testing.assert_array_equal(sup.on_command(stamp, [0.0, 0.1], now), [0.0, 0.0])
    assert sup.status()["reason"] == reason and sup.counters[reason] == 1


def test_nan_command_and_state():
    sup = _ready()
    np.testing.assert_array_equal(sup.on_command(1.0, [0.0, math.nan], 1.0), [0.0, 0.0])
    assert sup.counters["nan_command"] == 1
    sup.on_state(1.001, [0.0, math.nan], [0.0, 0.0], now=1.001)
    np.testing.assert_array_equal(sup.on_command(1.001, [0.0, 0.1], 1.001), [0.0, 0.0])
    assert sup.status()["reason"] == "nan_state"


def test_no_state_zero():
    sup = SafetySupervisor()
    np.testing.assert_array_equal(sup.on_command(1.0, [0.0, 0.1], 1.0), [0.0, 0.0])


def test_soft_limit_brakes_opposing_active_velocity():
    sup = SafetySupervisor()                             # acrobot: elbow active
    sup.on_state(1.0, [0.0, 0.0], [5.0, 42.0], now=1.0)
    tau = sup.on_command(1.0, [0.0, 0.1], 1.0)
    assert tau[0] == 0.0 and -0.05 <= tau[1] < 0.0
    assert sup.status()["state"] == "limited" and sup.counters["braked"] == 1
    sup = SafetySupervisor(SupervisorConfig(brake=False))
    sup.on_state(1.0, [0.0, 0.0], [41.0, -3.0], now=1.0)
    np.testing.assert_array_equal(sup.on_command(1.0, [0.0, 0.1], 1.0), [0.0, 0.0])


def test_trip_latches_until_reset():
    sup = _ready()
    assert sup.on_state(1.001, [0.0, 0.0], [0.0, 46.0], now=1.001)
    assert sup.status()["state"] == "tripped"
    ok, _ = sup.reset()
    assert not ok and sup.tripped                        # still too fast
    sup.on_state(1.002, [0.0, 0.0], [0.0, 1.0], now=1.002)
    for _ in range(5):
        np.testing.assert_array_equal(sup.on_command(1.002, [0.0, 0.1], 1.002), [0.0, 0.0])
    np.testing.assert_array_equal(sup.watchdog(1.002), [0.0, 0.0])
    assert sup.status()["state"] == "tripped"
    ok, _ = sup.reset()
    assert ok and not sup.tripped
    np.testing.assert_array_equal(sup.on_command(1.002, [0.0, 0.1], 1.002), [0.0, 0.1])


def test_watchdog_zero_within_two_periods():
    sup = _ready()
    sup.on_command(1.0, [0.0, 0.1], 1.0)
    assert sup.watchdog(1.0 + P) is None
    np.testing.assert_array_equal(sup.watchdog(1.0 + 2 * P), [0.0, 0.0])
    assert sup.status()["reason"] == "nmpc_silent"
