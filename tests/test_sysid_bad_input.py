"""dp_sysid bad input: each a SysidError / ParamsError naming the file, topic or field."""

from __future__ import annotations

import numpy as np
import pytest

from dp_model import ParamsError, load_params, load_shipped
from dp_sysid.bags import read_trajectory, write_trajectory
from dp_sysid.cli import main
from dp_sysid.config import FitConfig
from dp_sysid.fit import fit
from dp_sysid.objective import build_windows
from dp_sysid.trajectory import SysidError, Trajectory


def _traj(n: int = 200, dt: float = 0.005) -> Trajectory:
    t = np.arange(n) * dt
    q = np.stack([0.3 * np.cos(6 * t), 0.1 * np.sin(6 * t)], axis=1)
    dq = np.stack([-1.8 * np.sin(6 * t), 0.6 * np.cos(6 * t)], axis=1)
    tau = np.zeros((n, 2))
    return Trajectory(t, q, dq, tau, {"key": "k", "label": "lab", "group": "free", "aborted": False})


@pytest.mark.unit
def test_roundtrip_and_torque_matching(tmp_path):
    tr = _traj()
    tr.tau[:, 1] = np.linspace(0, 0.01, tr.n_samples)
    bag = write_trajectory(tmp_path / "b", tr)
    back = read_trajectory(bag)
    assert back.n_samples == tr.n_samples and back.meta["label"] == "lab"
    np.testing.assert_allclose(back.q, tr.q)
    np.testing.assert_allclose(back.tau, tr.tau)
    np.testing.assert_allclose(back.dt, tr.dt, atol=1e-9)


@pytest.mark.unit
def test_corrupt_bag(tmp_path):
    bag = write_trajectory(tmp_path / "b", _traj())
    mcap = next(bag.glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 3])          # truncated storage file
    with pytest.raises(SysidError, match=str(bag)):
        read_trajectory(bag)
    (bag / "metadata.yaml").write_text("not: [valid")
    with pytest.raises(SysidError, match="corrupt or truncated"):
        read_trajectory(bag)


@pytest.mark.unit
def test_missing_topic(tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    with Writer(tmp_path / "b", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/other", "std_msgs/msg/String", typestore=ts)
        w.write(c, 1, ts.serialize_cdr(ts.types["std_msgs/msg/String"](data="x"), "std_msgs/msg/String"))
    with pytest.raises(SysidError, match="topic '/joint_states' is missing"):
        read_trajectory(tmp_path / "b")


@pytest.mark.unit
def test_nan_samples(tmp_path):
    tr = _traj()
    tr.dq[17, 1] = np.nan
    bag = write_trajectory(tmp_path / "b", tr)
    with pytest.raises(SysidError, match=r"'/joint_states' field 'velocity' has 1 NaN.*message 17"):
        read_trajectory(bag)


@pytest.mark.closed_loop
def test_too_short_for_window(tmp_path):
    bag = write_trajectory(tmp_path / "b", _traj(n=30))
    tr = read_trajectory(bag)
    with pytest.raises(SysidError, match="too short for one window"):
        build_windows([tr], 80, 80)
    with pytest.raises(SysidError, match="too short for one window"):
        read_trajectory(bag, min_transitions=80)
    with pytest.raises(SysidError, match="too short"):
        fit([tr], load_shipped(), FitConfig(min_tail_steps=80, print_level=0))


@pytest.mark.unit
def test_bad_parameter_file(tmp_path, capsys):
    p = tmp_path / "p.yaml"
    p.write_text("parameters: {P1: 6.5e-4, P2: 1.75e-4, P3: 1.84e-4, P4: 0.09, P5: 0.03, P6: 2e-4,"
                 " b1: -1.0, b2: 0, cf1: 0, cf2: 0, d1: 0, d2: 0}\n")
    with pytest.raises(ParamsError, match="field 'b1' is negative"):
        load_params(p)
    bag = write_trajectory(tmp_path / "b", _traj())
    assert main(["validate", str(p), str(bag)]) == 2
    assert "b1" in capsys.readouterr().err


@pytest.mark.unit
def test_bad_archive(tmp_path):
    f = tmp_path / "x.npz"
    np.savez(f, a=np.zeros(3))
    assert main(["import-npz", str(f), "-o", str(tmp_path / "out")]) == 2


@pytest.mark.unit
def test_bad_init_json(tmp_path, capsys):
    bag = write_trajectory(tmp_path / "b", _traj())
    j = tmp_path / "init.json"
    j.write_text('{"P1": 6.5e-4, "P2": 1.75e-4, "P3": 1.84e-4, "P4": 0.09, "P5": 0.03, "P6": 2e-4,'
                 ' "b1": 0, "b2": 0, "cf1": "x", "cf2": 0, "d1": 0, "d2": 0}')
    assert main(["fit", str(bag), "--params-init", str(j), "-q", "-o", str(tmp_path / "o.yaml")]) == 2
    assert "cf1" in capsys.readouterr().err
    j.write_text("[1, 2")
    assert main(["fit", str(bag), "--params-init", str(j), "-q", "-o", str(tmp_path / "o.yaml")]) == 2
    assert str(j) in capsys.readouterr().err
