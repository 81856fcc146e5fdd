"""``dp-sysid excite --target cloudpendulum``: the excitation through the bridge's session loop.

Against ``FakeClient`` (the organisers' client simulated on SimPlant, in real time: runs are
kept to ~1.5 s). The torque checks index the design by the recorded stamps, so a loaded
machine that misses periods changes how many samples there are, not whether they match.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from dp_hardware_bridge.cloudpendulum import Secret
from dp_hardware_bridge.fake_client import VALID_TOKEN, FakeClient
from dp_hardware_bridge.sim_plant import SimPlantConfig
from dp_model import load_shipped
from dp_sysid.bags import read_trajectory, write_trajectory
from dp_sysid.cli import main
from dp_sysid.excite import (
    Excitation,
    ExciteConfig,
    VelocityGuard,
    bridge_config_for,
    burst_chirp,
    run_excitation_bridge,
)

pytestmark = pytest.mark.closed_loop

PARAMS = load_shipped("cell203")
FAKE_PLANT = {"period_s": 0.001, "substeps": 2}
SECRET = "tok-SECRET-0123456789abcdef"


def fake(**kw) -> FakeClient:
    return FakeClient(SimPlantConfig(**FAKE_PLANT), robot="acrobot", **kw)


def excite_index(traj, cfg):
    """Per sample: excitation index k (None before the torque went live)."""
    ns = np.round(traj.t * 1e9).astype(np.int64)          # stamps relative to the first sample
    t0 = traj.meta["excite_t0_ns"]
    t_exc = (ns - t0) * 1e-9
    k = np.where(ns >= t0, np.round(t_exc / cfg.period_s), -1).astype(int)
    return k, t_exc


def assert_bag_like_sim(bag, res, cfg, label):
    tr = read_trajectory(bag)
    assert tr.meta["label"] == label and tr.meta["key"] == cfg.kind and tr.meta["group"] == "exc"
    assert tr.meta["target"] == "cloudpendulum"
    assert tr.n_samples == res.traj.n_samples                     # every recorded sample is in the bag
    assert np.all(np.diff(tr.t) > 0)                              # measured stamps, increasing
    assert tr.meta["t0_ns"] == res.traj.meta["t0_ns"] > 1e18      # wall-clock stamps (ns)
    np.testing.assert_array_equal(tr.q, res.traj.q)
    np.testing.assert_array_equal(tr.dq, res.traj.dq)
    np.testing.assert_array_equal(tr.tau, res.traj.tau)
    assert np.all(tr.tau[:, 0] == 0.0)                            # shoulder passive
    assert np.abs(tr.tau).max() <= min(cfg.torque_limit_nm, 0.15) + 1e-12
    return tr


def test_multisine_through_the_bridge_matches_the_design(tmp_path):
    cfg = ExciteConfig(kind="multisine", duration_s=1.5, candidates=3)
    client = fake()
    bridge = bridge_config_for(cfg, record=False)
    res = run_excitation_bridge(cfg, PARAMS, bridge, client, Secret(VALID_TOKEN))
    assert res.complete and res.status["reason"] == "requested" and not res.traj.aborted
    bag = write_trajectory(tmp_path / "ms", res.traj, t0_ns=res.traj.meta["t0_ns"], effort=res.effort)
    tr = assert_bag_like_sim(bag, res, cfg, "oid_multisine")

    exc = Excitation(cfg, PARAMS)                                 # same seed -> same design
    assert tr.meta["design"] == pytest.approx(exc.design)
    k, _ = excite_index(tr, cfg)
    live = (k >= 0) & (k < exc.n)
    assert live.sum() > 0.5 * exc.n                               # most of the design ran (loaded CI: margin)
    np.testing.assert_allclose(tr.tau[live, 1], exc.u_plan[k[live]], rtol=0, atol=1e-12)
    assert np.all(tr.tau[~live] == 0.0)                           # warm-up and the end: zero
    assert np.abs(tr.tau[:, 1]).max() > 0.5 * exc.design["amplitude_nm"]
    # the cell got it: pure torque mode, the same elbow torques, zero and a stop at the end
    assert client.kp == [0.0, 0.0] and client.booking["experiment_type"] == "Acrobot"
    sent = np.array([t[1:] for t in client.torque_log])
    assert np.all(sent[:, 0] == 0.0) and tuple(sent[-1]) == (0.0, 0.0) and client.stopped_by_client
    assert np.isin(tr.tau[live, 1], sent[:, 1]).all()


def test_chirp_via_the_cli_with_the_fake_client(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("DP_FAKE_CLIENT", json.dumps(FAKE_PLANT))
    monkeypatch.delenv("CLOUDPENDULUM_TOKEN", raising=False)
    bag = tmp_path / "chirp"
    rc = main(["excite", "--kind", "chirp", "--duration", "1.5", "--target", "cloudpendulum", "--cell", "203",
               "--experiment-type", "Acrobot", "--fake-client", "--no-record", "--bag", str(bag)])
    out = capsys.readouterr()
    assert rc == 0, out.err
    assert f"wrote {bag}: oid_chirp" in out.out and "torque live after" in out.err
    tr = read_trajectory(bag)
    assert tr.meta["target"] == "cloudpendulum" and tr.meta["bridge"]["cell_id"] == 203
    assert np.all(np.diff(tr.t) > 0) and np.all(tr.tau[:, 0] == 0.0) and not tr.aborted
    # replay the guarded chirp on the recorded velocities: the torque sent is the design's
    cfg = ExciteConfig(kind="chirp", duration_s=1.5)
    n = round(cfg.duration() / cfg.period_s)
    k, t_exc = excite_index(tr, cfg)
    guard = VelocityGuard(cfg.velocity_limit_rad_s, brake_nm=cfg.torque_limit_nm)
    want = np.array([guard(tr.dq[i], burst_chirp(t_exc[i], cfg)) if 0 <= k[i] < n else 0.0
                     for i in range(tr.n_samples)])
    assert guard.trips == tr.meta["guard_trips"]
    np.testing.assert_allclose(tr.tau[:, 1], want, rtol=0, atol=1e-12)
    assert ((k >= 0) & (k < n)).sum() > 0.5 * n and np.abs(tr.tau[:, 1]).max() > 0.05


@pytest.mark.parametrize("method", ["get_velocity", "set_torque"])
def test_server_error_mid_excitation_zero_torque_stop_and_aborted_bag(tmp_path, method):
    cfg = ExciteConfig(kind="chirp", duration_s=1.5)
    client = fake(valid_tokens=(SECRET,), echo_token_in_errors=True, fail_at={method: 0.6})
    logs: list[str] = []
    res = run_excitation_bridge(cfg, PARAMS, bridge_config_for(cfg, record=False), client, Secret(SECRET),
                                log=lambda lv, t: logs.append(f"{lv} {t}"))
    assert res.status["reason"] == "server_error" and not res.complete
    assert client.torque_log[-1][1:] == (0.0, 0.0) and client.stopped_by_client
    assert client.calls["stop_experiment"] == 1 and client.torque_log[-1][0] < 1.0   # at once
    bag = write_trajectory(tmp_path / "aborted", res.traj, t0_ns=res.traj.meta["t0_ns"], effort=res.effort)
    tr = read_trajectory(bag)
    assert tr.aborted and tr.meta["abort_reason"].startswith("server_error: ")
    assert f"{method} failed" in tr.meta["abort_reason"] and "***" in tr.meta["abort_reason"]
    # every sample read before the error is in the bag (a read whose send failed: with zero torque)
    iterations = res.status["counters"]["iterations"]
    assert tr.n_samples == iterations + (method == "set_torque")
    assert tr.meta["abort_t"] == pytest.approx(tr.t[-1]) and 0.35 < tr.t[-1] < 0.7
    if method == "set_torque":
        assert tr.tau[-1, 1] == 0.0
    assert np.abs(tr.tau[:, 1]).max() > 0.0                       # the excitation was running
    # the token is nowhere: not in the logs, the status, or any byte of the bag
    blob = b"".join(p.read_bytes() for p in bag.rglob("*") if p.is_file())
    assert SECRET.encode() not in blob and SECRET not in json.dumps(res.status)
    assert SECRET not in "".join(logs)
    assert any("server_error" in ln for ln in logs)


def test_free_swing_books_the_release_state_and_sends_no_torque(tmp_path):
    cfg = ExciteConfig(kind="free-swing", q1_0=1.2, duration_s=1.0)
    bridge = bridge_config_for(cfg, record=False)
    assert bridge.initial_state == [1.2, 0.0] and bridge.experiment_time_s == pytest.approx(2.0)
    client = fake()
    res = run_excitation_bridge(cfg, PARAMS, bridge, client, Secret(VALID_TOKEN))
    assert res.complete and client.booking["initial_state"] == [1.2, 0.0]
    tr = read_trajectory(write_trajectory(tmp_path / "free", res.traj, t0_ns=res.traj.meta["t0_ns"]))
    assert tr.meta["label"] == "free_q1=1.2" and tr.meta["group"] == "free" and tr.meta["excite_t0_ns"] == 0
    assert abs(tr.q[0, 0] - 1.2) < 0.05 and np.all(tr.tau == 0.0) and tr.duration_s > 0.8
    with pytest.raises(ValueError, match="60"):                  # bookings are at most 60 s
        bridge_config_for(ExciteConfig(kind="chirp", duration_s=70.0))


def test_missing_client_package_gives_the_clear_message(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("CLOUDPENDULUM_TOKEN", SECRET)
    bag = tmp_path / "never"
    rc = main(["excite", "--kind", "chirp", "--target", "cloudpendulum", "--cell", "203", "--bag", str(bag)])
    out = capsys.readouterr()
    assert rc == 2 and not bag.exists()
    for word in ("cloudpendulumclient", "JupyterHub", "not on PyPI", "docs/hardware.md", "--fake-client"):
        assert word in out.err
    assert SECRET not in out.out + out.err
