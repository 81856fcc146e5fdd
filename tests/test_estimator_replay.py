"""A real closed-loop run (ctrlrun_*.npz) as a rosbag2 bag, and ``dp-bringup replay`` on it."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from conftest import need_cell202
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from dp_msgs_py import topics
from dp_sysid.bags import read_trajectory
from dp_sysid.cli import main as sysid_main
from dp_sysid.npz import CTRLRUN_EFFORT_NOTE, RECORDED_STATE
from dp_sysid.trajectory import SysidError

RUN = "ctrlrun_pendubot_202_20260722-130036"


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    npz = need_cell202() / f"{RUN}.npz"
    if not npz.is_file():
        pytest.skip(f"closed-loop run not found at {npz}")
    out = tmp_path_factory.mktemp("bags")
    assert sysid_main(["import-npz", str(npz), "-o", str(out)]) == 0
    return npz, out / RUN


def _messages(bag):
    ts = get_typestore(Stores.ROS2_JAZZY)
    got: dict[str, list] = {}
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    with Reader(bag) as r:
        for conn, log_ns, raw in r.messages():
            got.setdefault(conn.topic, []).append((log_ns, ts.deserialize_cdr(raw, conn.msgtype)))
    return got, meta.get("custom_data") or {}


@pytest.mark.data
@pytest.mark.closed_loop
def test_bag_samples_equal_the_npz(converted):
    npz, bag = converted
    d = np.load(npz)
    n = int(d["n_act"])
    got, custom = _messages(bag)
    js, cmd, rec = got[topics.JOINT_STATES], got[topics.COMMAND], got[RECORDED_STATE]
    assert len(js) == len(cmd) == len(rec) == n
    stamps = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m in js])
    want_ns = np.round(d["sample_time_hist"][:n] * 1e9).astype(np.int64)
    assert np.array_equal(stamps, want_ns)                       # to 1 ns
    assert np.abs(stamps * 1e-9 - d["sample_time_hist"][:n]).max() <= 1e-9
    assert np.array_equal([log for log, _ in js], want_ns)
    pos = np.array([m.position for _, m in js])
    vel = np.array([m.velocity for _, m in js])
    eff = np.array([m.effort for _, m in js])
    assert np.array_equal(pos, d["q_hist"][1:n + 1])              # q_hist[i+1] is sample i
    assert np.array_equal(vel, d["dq_hw_hist"][:n])
    assert np.array_equal(eff[1:], d["tau_hist"][:n - 1]) and np.array_equal(eff[0], [0.0, 0.0])
    assert np.array_equal([m.effort for _, m in cmd], d["tau_hist"][:n])
    assert np.array_equal([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m in cmd], want_ns)
    assert np.array_equal([np.concatenate([m.position, m.velocity]) for _, m in rec], d["x_meas_hist"][:n])
    info = json.loads(got["/sysid/info"][0][1].data)
    assert info["effort"] == CTRLRUN_EFFORT_NOTE and "tau_hist[i-1]" in info["effort"]
    assert info["plant"] == "pendubot"
    assert custom.get("sysid.effort") == CTRLRUN_EFFORT_NOTE
    # The identification reader takes the bag too: the command applied during step i is tau_hist[i].
    tr = read_trajectory(bag)
    assert tr.n_samples == n and np.array_equal(tr.tau, d["tau_hist"][:n])


@pytest.mark.unit
def test_import_rejects_a_ctrlrun_without_its_fields(tmp_path):
    from dp_sysid.npz import load_ctrlrun

    f = tmp_path / "ctrlrun_bad.npz"
    np.savez(f, sample_time_hist=np.arange(3.0), n_act=np.int64(3))
    with pytest.raises(SysidError, match="ctrlrun_bad.npz.*q_hist"):
        load_ctrlrun(f)


@pytest.mark.data
@pytest.mark.closed_loop
def test_replay_reports_and_plots(converted, tmp_path):
    from dp_bringup.cli import main as bringup_main

    _, bag = converted
    out = tmp_path / "replay"
    assert bringup_main(["replay", str(bag), "-o", str(out)]) == 0
    rep = json.loads((out / "replay.json").read_text())
    assert (out / "replay.png").stat().st_size > 10_000 and (out / "replay.txt").is_file()
    assert rep["robot"] == "pendubot" and rep["samples"] > 6000
    vel = rep["velocity_error_vs_zero_phase_reference"]
    assert set(vel) == {"raw_hardware", "ours", "recorded_estimate"}
    # Our estimate beats the recorded one (the spec's filter) on this run.
    assert vel["ours"]["p95_rad_s"] < vel["recorded_estimate"]["p95_rad_s"]
    assert rep["failed_solves"] == 0
    assert all(np.isfinite(rep["command_rms_difference_N_m"]))


@pytest.mark.unit
def test_recorded_state_topic_names_agree():
    from dp_bringup.replay import RECORDED_STATE as in_replay

    assert in_replay == RECORDED_STATE
