"""In-process: the reference server's latched topics reach a subscriber created after it."""

from __future__ import annotations

import numpy as np
import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory

from dp_model import load_shipped, shipped_params_path
from dp_msgs_py import msg_json, qos, topics, trajectory_to_reference
from dp_msgs_py.runtime import make_executor, spin_until
from dp_reference import ReferenceFileError, load_reference, shipped_reference_path
from dp_reference.node import ReferenceServer, ReferenceServerConfig, load_for_config

pytestmark = pytest.mark.ros


def test_late_subscriber_receives_whole_reference(ros) -> None:
    server = ReferenceServer(context=ros, parameter_overrides=[
        Parameter("robot", value="pendubot"), Parameter("mode", value="compliant"),
        Parameter("params_file", value=str(shipped_params_path()))])
    ex = make_executor(ros)
    ex.add_node(server)
    ex.spin_once(timeout_sec=0.05)          # the server has published before anyone listens

    late = Node("late_listener", context=ros)
    got: dict[str, object] = {}
    late.create_subscription(JointTrajectory, topics.REFERENCE, lambda m: got.setdefault("traj", m),
                             qos.LATCHED)
    late.create_subscription(String, topics.REFERENCE_INFO, lambda m: got.setdefault("info", m),
                             qos.LATCHED)
    ex.add_node(late)
    try:
        assert spin_until(ex, lambda: "traj" in got and "info" in got, timeout_s=10.0)
    finally:
        ex.shutdown()
        late.destroy_node()
        server.destroy_node()

    ref = load_reference(shipped_reference_path("pendubot", "compliant"))
    X, U, dt = trajectory_to_reference(got["traj"])
    assert X.shape == ref.X.shape and np.array_equal(X, ref.X)
    assert np.array_equal(U, ref.U)
    assert dt == pytest.approx(ref.dt, abs=1e-12)
    info = msg_json(got["info"])
    assert info["robot"] == "pendubot" and info["mode"] == "compliant"
    assert info["params_sha256"] == load_shipped().sha256()
    assert info["nodes"] == ref.nodes and info["dt"] == ref.dt and info["T"] == ref.meta["T"]
    assert info["file"].endswith("pendubot_compliant_cell203.npz")


def test_server_refuses_mismatched_params(tmp_path) -> None:
    from dp_model import save_params

    other = save_params(tmp_path / "other.yaml", load_shipped().scaled(P4=1.02))
    cfg = ReferenceServerConfig(robot="acrobot", mode="compliant", params_file=str(other))
    with pytest.raises(ReferenceFileError, match="params_sha256"):
        load_for_config(cfg)
    cfg = ReferenceServerConfig(reference_file=str(shipped_reference_path("acrobot", "assisted")))
    assert load_for_config(cfg).mode == "assisted"
