"""CloudPendulum session and loop (no ROS) against the fake client on SimPlant.

The loop's logic (booking, clipping, stale commands, errors, stalls, aborts, stop requests) runs
on a virtual clock (``conftest.VirtualClock``): same result on any machine and load.  The
bridge's real-time behaviour is tested in test_cloudpendulum_startup.py and _swingup.py.
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import VirtualClock

from dp_hardware_bridge.cloudpendulum import (
    BridgeConfig,
    BridgeLoop,
    ClientMissingError,
    CloudPendulumSession,
    Secret,
    TokenError,
    import_client_class,
    mask,
    read_token,
)
from dp_hardware_bridge.fake_client import VALID_TOKEN, FakeClient
from dp_hardware_bridge.sim_plant import SimPlantConfig

TOKEN = Secret(VALID_TOKEN)


def fake_client(clock: VirtualClock, **kw) -> FakeClient:
    return FakeClient(SimPlantConfig(), monotonic=clock.monotonic, sleep=clock.sleep, **kw)


def run_loop(client: FakeClient, clock: VirtualClock, command=None, watchdog: bool = False,
             **cfg) -> tuple[BridgeLoop, list]:
    """One booking through BridgeLoop on ``clock``; ``command(reading) -> tau``; returns the loop
    and log lines.  ``watchdog``: ``check_stall`` every 50 ms, as the node's watchdog thread."""
    logs: list[tuple[str, str]] = []
    config = BridgeConfig(**{"experiment_time_s": 0.5, "record": False, **cfg})
    session = CloudPendulumSession(client, TOKEN, config, log=lambda lv, t: logs.append((lv, t)),
                                   monotonic=clock.monotonic, wall_ns=clock.time_ns)

    def source(r, deadline):
        return None if command is None else (command(r), r.stamp_ns)

    loop = BridgeLoop(session, source, sleep=clock.sleep)
    if watchdog:
        clock.call_every(0.05, loop.check_stall)
    loop.run()
    assert loop.finished.is_set()
    return loop, logs


@pytest.mark.unit
def test_missing_client_gives_the_clear_message():
    with pytest.raises(ClientMissingError) as e:
        import_client_class()
    text = str(e.value)
    for word in ("cloudpendulumclient", "JupyterHub", "pip install", "not on PyPI", "docs/hardware.md"):
        assert word in text


@pytest.mark.ros
def test_missing_client_console_script_exits_with_the_message(tmp_path):
    env = {**os.environ, "CLOUDPENDULUM_TOKEN": "tok-" + "x" * 20, "ROS_AUTOMATIC_DISCOVERY_RANGE": "OFF"}
    out = subprocess.run([sys.executable, "-m", "dp_hardware_bridge.cloudpendulum_node"], env=env,
                         capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert out.returncode == 2, out.stderr
    assert "cloudpendulumclient" in out.stderr and "JupyterHub" in out.stderr
    assert "tok-" + "x" * 20 not in out.stdout + out.stderr


@pytest.mark.unit
def test_token_from_env_or_file_and_masked(tmp_path):
    s = read_token(env={"CLOUDPENDULUM_TOKEN": " abc-123-secret \n"})
    assert s.reveal() == "abc-123-secret" and str(s) == "***" and "abc" not in repr(s) and "abc" not in f"{s}"
    f = tmp_path / "token"
    f.write_text("# my token\nfile-token-42\n")
    assert read_token(str(f), env={"CLOUDPENDULUM_TOKEN": "other"}).reveal() == "file-token-42"
    with pytest.raises(TokenError, match="CLOUDPENDULUM_TOKEN"):
        read_token(env={})
    with pytest.raises(TokenError, match="cannot read"):
        read_token(str(tmp_path / "missing"))
    assert mask("error for file-token-42 at x", Secret("file-token-42")) == "error for *** at x"


@pytest.mark.unit
def test_config_limits():
    with pytest.raises(ValueError, match="60"):
        BridgeConfig(experiment_time_s=90)
    with pytest.raises(ValueError, match="torque_limit_nm"):
        BridgeConfig(torque_limit_nm=0.2)
    with pytest.raises(ValueError, match="experiment_type"):
        BridgeConfig(experiment_type="Cartpole")


@pytest.mark.unit
def test_booking_pure_torque_clip_and_end_of_booking():
    clock = VirtualClock()
    client = fake_client(clock, robot="pendubot")
    k = iter(range(10**6))
    loop, logs = run_loop(client, clock, command=lambda r: [0.3 * (-1) ** next(k), 0.0],
                          experiment_type="Pendubot", cell_id=202, initial_state=[0.1, 0.0])
    assert loop.reason == "end_of_booking" and not loop.fault
    assert client.booking["cell_id"] == 202 and client.booking["experiment_type"] == "Pendubot"
    assert client.booking["initial_state"] == [0.1, 0.0]
    assert client.kp == [0.0, 0.0] and client.kd == [0.0, 0.0]
    taus = np.array([t[1:] for t in client.torque_log])
    assert np.max(np.abs(taus)) == pytest.approx(0.15)          # clipped locally to the platform limit
    assert tuple(taus[-1]) == (0.0, 0.0) and client.stopped_by_client
    assert loop.session.video_url.endswith(".mp4")
    # 400 Hz on the absolute schedule up to the end margin: (0.5 - 0.05) s / 2.5 ms
    assert abs(loop.iterations - 180) <= 1 and loop.overruns == 0 and loop.stale == 0
    assert np.allclose(np.diff([t[0] for t in client.torque_log[1:-1]]), 0.0025)
    assert any("video https://fake" in t for _, t in logs)


@pytest.mark.unit
def test_stale_or_missing_command_sends_zero():
    clock = VirtualClock()
    client = fake_client(clock, robot="acrobot")
    config = BridgeConfig(experiment_type="Acrobot", experiment_time_s=0.3, record=False,
                          live_after_answers=0)
    session = CloudPendulumSession(client, TOKEN, config, monotonic=clock.monotonic, wall_ns=clock.time_ns)
    old = {}

    def source(r, deadline):       # always answers the first sample only: stale from then on
        old.setdefault("stamp", r.stamp_ns)
        return [0.0, 0.1], old["stamp"]

    loop = BridgeLoop(session, source, sleep=clock.sleep)
    assert loop.run() == "end_of_booking"
    taus = np.array([t[1:] for t in client.torque_log])
    # start_experiment's zero, the one warm-up iteration's zero, then live: the first sample's
    # command is sent while at most command_timeout_periods (4) old, zero from then on
    assert loop.iterations == 100 and loop.live_iteration == 1
    assert np.flatnonzero(taus[:, 1]).tolist() == [2, 3, 4, 5]
    assert loop.stale == loop.stale_live == loop.iterations - 5


@pytest.mark.unit
def test_server_runtime_error_mid_run_zero_torque_and_clean_stop():
    clock = VirtualClock()
    client = fake_client(clock, robot="acrobot", fail_at={"get_velocity": 0.2})
    loop, logs = run_loop(client, clock, command=lambda r: [0.0, 0.05], experiment_type="Acrobot",
                          experiment_time_s=2.0)
    assert loop.reason == "server_error" and loop.fault
    assert "get_velocity failed: get_velocity: internal server error" in loop.detail
    assert client.torque_log[-1][1:] == (0.0, 0.0) and client.stopped_by_client
    assert loop.session.video_url and not loop.session.stop_errors
    assert 0.2 <= client.torque_log[-1][0] < 0.2 + 0.0025        # stopped at once, not at the end
    assert any(lv == "error" and "server_error" in t for lv, t in logs)


@pytest.mark.unit
def test_two_second_stall_is_detected_while_the_call_hangs():
    clock = VirtualClock()
    client = fake_client(clock, robot="acrobot", stall_at={"get_torque": (0.2, 2.5)})
    t0 = clock.monotonic()
    loop, logs = run_loop(client, clock, command=lambda r: [0.0, 0.05], watchdog=True,
                          experiment_type="Acrobot", experiment_time_s=5.0)
    assert loop.reason == "stall" and loop.fault
    # the watchdog (polling every 50 ms) names the 2-s gap: the hanging call or the loop's
    assert ("get_torque has not returned for 2.0" in loop.detail
            or "no loop iteration for 2.0" in loop.detail), loop.detail
    assert clock.monotonic() - t0 < 0.2 + 2.5 + 0.1              # not at the end of the booking
    assert client.ended is not None and np.all(client.tau == 0.0)   # session dead, torque zero
    assert client.calls.get("stop_experiment", 0) == 1           # a stop was attempted
    assert loop.session.stop_errors                              # ... and the dead session said so


@pytest.mark.unit
def test_stall_detected_by_the_loop_itself_without_watchdog():
    clock = VirtualClock()
    client = fake_client(clock, robot="acrobot", stall_at={"get_position": (0.1, 2.2)})
    loop, _ = run_loop(client, clock, command=lambda r: [0.0, 0.0], experiment_type="Acrobot",
                       experiment_time_s=5.0)
    assert loop.reason == "stall" and "get_position took" in loop.detail


@pytest.mark.unit
def test_velocity_abort():
    clock = VirtualClock()
    client = fake_client(clock, robot="pendubot")
    loop, _ = run_loop(client, clock, command=lambda r: [0.05, 0.0], experiment_type="Pendubot",
                       initial_state=[1.5, 0.0], velocity_abort_rad_s=2.0, experiment_time_s=3.0)
    assert loop.reason == "velocity_abort" and loop.max_abs_velocity > 2.0
    assert client.torque_log[-1][1:] == (0.0, 0.0) and client.stopped_by_client


@pytest.mark.unit
def test_stop_request_during_loop_and_rejected_token_masked():
    clock = VirtualClock()
    client = fake_client(clock, robot="acrobot")
    config = BridgeConfig(experiment_type="Acrobot", experiment_time_s=5.0, record=False)
    session = CloudPendulumSession(client, TOKEN, config, monotonic=clock.monotonic, wall_ns=clock.time_ns)
    loop = BridgeLoop(session, lambda r, d: None, sleep=clock.sleep)
    clock.call_at(clock.t + 0.2, lambda: loop.request_stop("shutdown"))
    assert loop.run() == "shutdown" and not loop.fault
    assert client.torque_log[-1][1:] == (0.0, 0.0) and client.stopped_by_client
    assert 0.2 <= client.torque_log[-1][0] < 0.2 + 0.0025         # at the next iteration

    secret = Secret("tok-SECRET-abcdef")
    client = FakeClient(SimPlantConfig(), echo_token_in_errors=True)
    session = CloudPendulumSession(client, secret, config)
    loop = BridgeLoop(session, lambda r, d: None)
    assert loop.run() == "start_failed"
    assert "invalid user token ***" in loop.detail and "tok-SECRET" not in str(loop.status())
