"""End-to-end: the whole graph in lock-step (in-process), assertions from the bag's raw messages."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

import dp_model
from dp_bringup.cli import run_sim
from dp_bringup.graph import SimOptions, node_specs, parse_disturbances

TS = get_typestore(Stores.ROS2_JAZZY)
ACTIVE = {"acrobot": 1, "pendubot": 0}


def raw_messages(bag: Path) -> dict[str, list[tuple[int, object]]]:
    """topic -> [(log ns, deserialized message)] straight from the bag."""
    out: dict[str, list] = {}
    with Reader(bag) as r:
        for conn, log_ns, raw in r.messages():
            out.setdefault(conn.topic, []).append((log_ns, TS.deserialize_cdr(raw, conn.msgtype)))
    return out


def stamp_ns(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def wrapped(a: float) -> float:
    return abs((a + math.pi) % (2 * math.pi) - math.pi)


def _run(tmp: Path, robot: str, disturbances: list[str] | None = None) -> dict:
    opts = SimOptions(robot=robot, mode="compliant", disturbances=disturbances or [],
                      bag_dir=tmp / "bag", in_process=True, lockstep=True)
    out = run_sim(opts, tmp, report=True, plot=True, wall_timeout_s=240.0, quiet=True)
    out["report"] = json.loads(Path(out["report_json"]).read_text())
    out["msgs"] = raw_messages(out["bag"])
    return out


@pytest.fixture(scope="module", params=["acrobot", "pendubot"])
def nominal(request, tmp_path_factory):
    return request.param, _run(tmp_path_factory.mktemp(f"run_{request.param}"), request.param)


@pytest.mark.ros
@pytest.mark.closed_loop
def test_run_completes_with_files(nominal):
    robot, out = nominal
    # "exception": the plant's safety limit ended the run early (judged by test_upright_at_the_end)
    assert out["result"].reason in ("duration", "exception") and out["result"].error is None
    for k in ("report_txt", "report_json", "figure"):
        assert Path(out[k]).stat().st_size > 0
    assert (Path(out["run_dir"]) / "params.yaml").exists()
    # the latched reference and its provenance are in the bag
    assert len(out["msgs"]["/reference"]) == 1
    info = json.loads(out["msgs"]["/reference/info"][0][1].data)
    assert info["robot"] == robot and info["params_sha256"] == dp_model.load_shipped().sha256()


@pytest.mark.ros
@pytest.mark.closed_loop
def test_supervisor_never_tripped_and_passive_zero(nominal):
    robot, out = nominal
    status = [json.loads(m.data) for _, m in out["msgs"]["/safety/status"]]
    assert status and all(s["state"] != "tripped" for s in status)
    assert all(s["counters"]["trips"] == 0 for s in status)
    cmds = np.array([list(m.effort) for _, m in out["msgs"]["/command"]])
    assert cmds.shape[0] > 1000
    assert np.all(cmds[:, 1 - ACTIVE[robot]] == 0.0)         # identically zero, not just small
    assert np.abs(cmds[:, ACTIVE[robot]]).max() > 0.01          # the driven joint did work
    # the last /command (by receive time) is zero: the supervisor's word at shutdown
    last = max(out["msgs"]["/command"], key=lambda lm: lm[0])[1]
    assert list(last.effort) == [0.0, 0.0]


@pytest.mark.ros
@pytest.mark.closed_loop
def test_report_agrees_with_raw_messages(nominal):
    robot, out = nominal
    rep, msgs = out["report"], out["msgs"]
    diag = [m for _, m in msgs["/nmpc/diagnostics"]]
    labels = diag[0].layout.dim[0].label.split(",")
    d = np.array([list(m.data) for m in diag])
    assert rep["loop_steps"] == len(diag)
    assert rep["failed_solves"] == int(np.sum(d[:, labels.index("status")] != 0))
    solve = d[:, labels.index("solve_time_s")]
    assert rep["solve_time"]["mean_ms"] == pytest.approx(solve.mean() * 1e3, rel=1e-9)
    assert rep["solve_time"]["p99_ms"] == pytest.approx(np.percentile(solve, 99) * 1e3, rel=1e-9)
    # unique samples in stamp order (start-up republishes sample 0)
    samples: dict[int, object] = {}
    for _, m in msgs["/joint_states"]:
        samples.setdefault(stamp_ns(m), m)
    ks = sorted(samples)
    last = samples[ks[-1]]
    assert rep["final_abs_q1_minus_pi_rad"] == pytest.approx(wrapped(last.position[0] - math.pi), abs=1e-12)
    assert rep["final_abs_q2_rad"] == pytest.approx(wrapped(last.position[1]), abs=1e-12)
    period = np.diff(np.array(ks)) * 1e-9
    assert rep["loop_period"]["mean_ms"] == pytest.approx(period.mean() * 1e3, rel=1e-9)
    cmds = np.array([list(m.effort) for _, m in msgs["/command"]])
    a = ACTIVE[robot]
    assert rep["peak_main_sent_nm"] == pytest.approx(np.abs(cmds[:, a]).max(), rel=1e-12)
    assert rep["peak_passive_sent_nm"] == 0.0
    states = np.array([list(m.velocity) for _, m in msgs["/state"]])
    assert rep["peak_abs_dq_filtered_rad_s"] == pytest.approx(np.abs(states).max(), rel=1e-12)
    # 1-step prediction error, recomputed sample by sample with the controller's model
    p = dp_model.load_shipped()
    eq, edq = [], []
    for k0, k1 in zip(ks[:-1], ks[1:], strict=True):
        m0, m1 = samples[k0], samples[k1]
        x0 = np.r_[m0.position, m0.velocity]
        x1 = np.asarray(dp_model.rk4_step(x0, np.asarray(m1.effort), (k1 - k0) * 1e-9, p))
        eq += [wrapped(x1[0] - m1.position[0]), wrapped(x1[1] - m1.position[1])]
        edq += list(np.abs(x1[2:] - np.asarray(m1.velocity)))
    assert rep["one_step_q_p95_rad"] == pytest.approx(np.percentile(eq, 95), rel=1e-6)
    assert rep["one_step_dq_p95_rad_s"] == pytest.approx(np.percentile(edq, 95), rel=1e-6)


@pytest.mark.ros
@pytest.mark.closed_loop
def test_upright_at_the_end(nominal):
    robot, out = nominal
    rep = out["report"]
    assert not rep["aborted"], rep["abort_reason"]
    assert rep["final_abs_q1_minus_pi_rad"] < 0.01, rep
    assert rep["final_abs_q2_rad"] < 0.01, rep


@pytest.mark.parametrize("robot,presets", [("acrobot", ["jump@5"]),
                                            ("pendubot", ["jump@5", "pulse@7", "pulse@9"])])
@pytest.mark.ros
@pytest.mark.closed_loop
def test_disturbance_presets_recover(tmp_path, robot, presets):
    """The spec's disturbance tests: the graph gets back upright by itself after each preset.

    Measured (see the closing note of issue 6): the acrobot leaves the upright after the jump,
    and the pendubot after the +15 mN m elbow pulse (a velocity change of ~19 rad/s on the
    passive elbow, beyond what 0.13 N m on the shoulder can catch); the recovery state machine
    then brakes, swings up again and holds.  Asserted: no safety exception or supervisor trip,
    no velocity near the platform limit, passive command identically 0, every disturbance
    applied, and after the last one a lasting return to upright that ends the run settled.
    """
    out = _run(tmp_path, robot, presets)
    rep, msgs = out["report"], out["msgs"]
    events = [json.loads(m.data) for _, m in msgs["/plant/events"]]
    applied = [e for e in events if e["kind"] == "disturbance"]
    assert [e["type"] for e in applied] == [p.split("@")[0] for p in presets]
    assert len(rep["disturbances"]) == len(presets)
    assert not rep["aborted"], rep["abort_reason"]
    status = [json.loads(m.data) for _, m in msgs["/safety/status"]]
    assert all(s["counters"]["trips"] == 0 for s in status)
    cmds = np.array([list(m.effort) for _, m in msgs["/command"]])
    assert np.all(cmds[:, 1 - ACTIVE[robot]] == 0.0)
    vel = np.array([list(m.velocity) for _, m in msgs["/joint_states"]])
    assert np.abs(vel).max() < 45.0
    assert rep["disturbances"][-1]["recovered"], rep["disturbances"]
    assert rep["final_abs_q1_minus_pi_rad"] < 0.02 and rep["final_abs_q2_rad"] < 0.02, rep
    # the recovery's mode changes are on /controller/mode, so a user sees why it braked
    modes = [json.loads(m.data) for _, m in msgs.get("/controller/mode", [])]
    assert any(m.get("to") == "BRAKE" for m in modes) and modes[-1]["to"] == "HOLD", modes


@pytest.mark.unit
def test_presets_and_parameters():
    d = parse_disturbances(["jump@5", "pulse@7", "pulse@9"], "pendubot")
    assert d[0] == {"kind": "jump", "t": 5.0, "state": [math.pi - 0.25, 0.25, 0.0, 0.0]}
    assert [(x["joint"], x["torque_nm"], x["duration_s"]) for x in d[1:]] == [(1, 0.015, 0.1),
                                                                             (1, -0.015, 0.1)]
    assert parse_disturbances(["pulse@2:-7"], "acrobot")[0]["joint"] == 0
    assert parse_disturbances(["pulses"], "pendubot") == d[1:]
    with pytest.raises(ValueError, match="unknown kind"):
        parse_disturbances(["kick@3"], "pendubot")
    specs = {s.name: s for s in node_specs(SimOptions(robot="acrobot", disturbances=["jump@5"]))}
    # 5 s + 10 s with recovery (brake, swing up again, settle), 5 s + 3 s without
    assert specs["sim_plant"].params["duration_s"] == pytest.approx(15.0)
    assert specs["nmpc"].params["recovery"] is True
    no_rec = {s.name: s for s in node_specs(SimOptions(robot="acrobot", disturbances=["jump@5"],
                                                       recovery=False))}
    assert no_rec["sim_plant"].params["duration_s"] == pytest.approx(8.0)
    assert no_rec["nmpc"].params["recovery"] is False
    assert "use_sim_time" not in specs["sim_plant"].params
    assert all(specs[n].params["use_sim_time"] for n in specs if n != "sim_plant")
    args = specs["sim_plant"].ros_args()
    assert args[:3] == ["--ros-args", "-r", "__node:=sim_plant"]
    dist = [a for a in args if a.startswith("disturbances:=")][0]
    assert json.loads(dist[len("disturbances:='"):-1])[0]["kind"] == "jump"
