"""Real subprocesses: SIGINT mid-swing leaves a readable bag ending in zero torque; dp-echo."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

pytestmark = pytest.mark.ros

BIN = Path(sys.executable).parent
TS = get_typestore(Stores.ROS2_JAZZY)


def _env(domain: int) -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    return env


def _domain(offset: int) -> int:
    return 1 + (os.getpid() + offset) % 100


def test_sigint_mid_swing_leaves_closed_bag_ending_in_zero(tmp_path):
    run = tmp_path / "run"
    dom = _domain(7)
    proc = subprocess.Popen([str(BIN / "dp-bringup"), "sim", "--robot", "pendubot", "--processes",
                             "--run-dir", str(run), "--no-report", "--domain-id", str(dom)],
                            env=_env(dom), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        # mid-run: the NMPC has excited the cell and identified it (its log says so), which
        # takes ~2.3 s of the plant's time, however slowly a loaded machine gets there
        log = run / "logs" / "nmpc.log"
        end = time.monotonic() + 120
        while time.monotonic() < end and not (log.exists()
                                              and "startup identification" in log.read_text()):
            assert proc.poll() is None, proc.stdout.read().decode()
            time.sleep(0.1)
        time.sleep(0.5)
        assert proc.poll() is None
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    text = out.decode()
    assert "run ended (interrupted)" in text, text
    assert proc.returncode == 1
    bag = run / "bag"
    assert (bag / "metadata.yaml").exists()
    cmds, samples = [], set()
    with Reader(bag) as r:
        for conn, log_ns, raw in r.messages():
            msg = TS.deserialize_cdr(raw, conn.msgtype)
            if conn.topic == "/command":
                cmds.append((log_ns, list(msg.effort)))
            elif conn.topic == "/joint_states":
                samples.add(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
    cmds.sort()
    effort = np.array([c[1] for c in cmds])
    assert np.abs(effort[:, 0]).max() > 0.005, "never swung: not interrupted mid-swing"
    assert max(samples) * 1e-9 < 6.5, "the run was not interrupted before its end"
    assert cmds[-1][1] == [0.0, 0.0]
    # every node stopped on its own (no SIGKILL needed)
    for name in ("sim_plant", "nmpc", "safety_supervisor", "recorder"):
        assert (run / "logs" / f"{name}.log").exists()
    assert not list(Path("/dev/shm").glob(f"*{proc.pid}*"))


def test_dp_echo_once_prints_a_joint_state(tmp_path):
    dom = _domain(13)
    env = _env(dom)
    plant = subprocess.Popen([str(BIN / "dp-sim-plant"), "--ros-args", "-p", "robot:=pendubot"],
                             env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        r = subprocess.run([str(BIN / "dp-echo"), "/joint_states", "--once", "--timeout", "30"],
                           env=env, capture_output=True, text=True, timeout=60)
    finally:
        plant.send_signal(signal.SIGINT)
        plant.wait(timeout=10)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[:3] == ["header:", "  stamp:", "    sec: 0"]
    text = r.stdout
    assert "name:\n- shoulder\n- elbow\n" in text
    for field in ("position:\n- ", "velocity:\n- ", "effort:\n- "):
        assert field in text
    assert lines[-1] == "---" and text.count("---") == 1
    # the sample is the plant's initial state, hanging at rest
    pos = lines.index("position:")
    assert [float(x[2:]) for x in lines[pos + 1:pos + 3]] == [0.0, 0.0]
    json.dumps(text)  # printable


def test_node_stops_on_sigint_even_if_started_with_sigint_ignored():
    """A background job of a non-interactive shell inherits SIGINT ignored; the node must still
    stop on it (zero torque, files closed), not hang until SIGKILL."""
    env = _env(_domain(17))
    plant = subprocess.Popen([str(BIN / "dp-sim-plant"), "--ros-args", "-p", "robot:=pendubot"],
                             env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        time.sleep(3.0)                                  # past start-up, spinning
        assert plant.poll() is None, plant.stdout.read()
        plant.send_signal(signal.SIGINT)
        assert plant.wait(timeout=15) == 0
    finally:
        if plant.poll() is None:
            plant.kill()
            plant.wait()
