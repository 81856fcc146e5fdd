"""Acceptance: the hardware run, dry, swings the pendubot up and holds it, in real time.

``dp-bringup hardware --robot pendubot --fake-client --realtime-priority 0``: what a user runs
on a CloudPendulum cell, in the default layout (composed: the bridge's loop thread answers each
sample with estimator, NMPC with recovery and safety supervisor; the recorder in its own
process), without any scheduling privilege and without a token, at the default 400 Hz, with
the organisers' client replaced by
``dp_hardware_bridge.fake_client`` (SimPlant advancing by wall time, default realism:
quantisation, noise, velocity lag; the latency is the real one of the requests and the graph).
Asserts physics from the recorded bag, the organisers' score on the measured positions: an
upright interval (|q1 - pi|, |q2| < 0.2 rad) of at least ``HOLD_S``, with exactly zero torque
on the passive elbow in every command and zero last.

Why the product's process graph and not the nodes on one in-process executor (this test until
2026-12-13): in one process the bridge's loop thread waits for the GIL while the executor
thread is inside the RTI's preparation, so samples start up to 3-5 ms late and their stamps
jitter; the first swing-up then succeeded in 5 of 12 runs at 200 Hz (the CI failure of that
day).  ``benchmarks/bridge_replica.py`` reproduces it in virtual time (README, "Sample times").
Measured on 2026-12-13 with this command (11 runs, 15-20 s bookings): upright within 1.8 s and
held for 5 s or more in every run; in 3 the hold was lost later.

The CI failure of that evening (velocity abort after a lost hold; the warm-up never saw 20
answers in time in a row) had two causes, both fixed: only the bridge ran under SCHED_FIFO, so
a loaded host delayed the other three processes of the answer path (``--realtime-priority``
now covers all of them); and the estimator built a CasADi function for each new substep count
inside the loop (13 ms per substep), so one late sample stalled it for 50-270 ms (the
prediction is now chained, every count built at start).  After the fix (2026-12-13, 5 runs of
this test): longest upright 9.8-18.2 s, latency p99 2.4-4.8 ms, max 14-22 ms (before: 150-430).

Since issue 20 this runs the composed answer path without raising any priority (before: one
process per node, all under SCHED_FIFO 50, which the CloudPendulum JupyterHub does not grant).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import unless_host_stole

from dp_bringup.bagdata import read_run
from dp_bringup.benchmark import upright_mask
from dp_model.robots import get_robot
from dp_msgs_py.runtime import CpuSteal

pytestmark = [pytest.mark.realtime, pytest.mark.ros]

BIN = Path(sys.executable).parent
ROBOT = "pendubot"
BOOKING_S = 20.0         # a swing-up (< 2 s to upright), room for a retry after a lost hold
HOLD_S = 5.0             # the longest upright interval must last this long
RATE_HZ = 400.0          # dp-bringup hardware's default


def longest_upright_s(t: np.ndarray, q: np.ndarray) -> float:
    """Longest run of consecutive samples inside the organisers' upright box (s)."""
    up = upright_mask(q)
    best, start = 0.0, None
    for k in range(len(t)):
        if up[k] and start is None:
            start = t[k]
        if start is not None and (not up[k] or k == len(t) - 1):
            best = max(best, float(t[k] - start))
            start = None
    return best


def test_longest_upright_s_counts_consecutive_samples():
    t = np.arange(10) * 0.5
    q = np.zeros((10, 2))
    q[:, 0] = np.pi
    q[3, 0] = 0.0                       # one sample down: 0-1 s, then 2-4.5 s upright
    assert longest_upright_s(t, q) == 2.5
    assert longest_upright_s(t, np.zeros((10, 2))) == 0.0


def test_hardware_dry_run_swings_up_and_holds_with_zero_passive_torque(tmp_path):
    run = tmp_path / "run"
    domain = 1 + (os.getpid() + 13) % 100
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    env.pop("DP_FAKE_CLIENT", None)     # the fake cell's defaults
    env.pop("CLOUDPENDULUM_TOKEN", None)    # a dry run needs no token
    steal = CpuSteal()
    with steal:
        proc = subprocess.run([str(BIN / "dp-bringup"), "hardware", "--robot", ROBOT, "--fake-client",
                               "--duration", str(BOOKING_S), "--rate", str(RATE_HZ), "--run-dir", str(run),
                               "--domain-id", str(domain), "--no-plot",
                               "--realtime-priority", "0"],     # no privilege: nothing raised
                              env=env, capture_output=True, text=True, timeout=BOOKING_S + 120)
    out = proc.stdout + proc.stderr
    # A crash writes no report; a velocity abort (a physics outcome) does, and is judged below.
    assert (run / "report.json").is_file(), out[-3000:]
    rep = json.loads((run / "report.json").read_text())
    data = read_run(run / "bag")
    t, q = data.joint_states.t, data.joint_states.position
    cmd = data.command.effort[np.argsort(data.command.log, kind="stable")]   # in receive order
    passive = get_robot(ROBOT).passive
    longest = longest_upright_s(t, q)
    summary = (f"longest upright {longest:.2f} s; first upright {rep['first_upright_s']} s; "
               f"final |q1-pi| {rep['final_abs_q1_minus_pi_rad']:.3f}, |q2| {rep['final_abs_q2_rad']:.3f}; "
               f"rate {rep['achieved_rate_hz']} Hz; aborted {rep['aborted']} {rep['abort_reason']}; "
               f"latency {rep['latency']}; {steal.describe()}")
    print(summary)
    # Whatever the host does: zero on the passive joint in every command, and a zero torque last.
    assert len(cmd) > 0.5 * BOOKING_S * RATE_HZ, summary
    assert np.all(cmd[:, passive] == 0.0), summary
    assert cmd[-1].tolist() == [0.0, 0.0], summary
    with unless_host_stole(steal):
        assert proc.returncode == 0, summary + "\n" + out[-2000:]
        assert not rep["aborted"], summary
        assert not rep["supervisor_tripped"], summary
        assert rep["achieved_rate_hz"] > 0.9 * RATE_HZ, summary
        assert longest >= HOLD_S, summary
