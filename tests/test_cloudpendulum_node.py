"""dp-cloudpendulum-bridge node in-process with the fake client: topics, status, exit paths, token."""

from __future__ import annotations

import json

import numpy as np
import pytest
import rclpy
from conftest import unless_host_stole
from rcl_interfaces.msg import Log, ParameterEvent
from rclpy.parameter import Parameter
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String

from dp_hardware_bridge.cloudpendulum import TIMING_FIELDS
from dp_hardware_bridge.cloudpendulum_node import BRIDGE_TIMING, CloudPendulumBridgeNode
from dp_hardware_bridge.fake_client import FakeClient
from dp_hardware_bridge.sim_plant import SimPlantConfig
from dp_msgs_py import command_to_joint_state, qos, topics
from dp_msgs_py.runtime import CpuSteal, make_executor, spin_until

pytestmark = pytest.mark.ros

TOKEN = "tok-SECRET-7f3a9c1e55d2"
RELIABLE_TOPICS = {"/rosout": Log, topics.SAFETY_STATUS: String, BRIDGE_TIMING: Float64MultiArray,
                   "/parameter_events": ParameterEvent}
TYPES = {Log: "rcl_interfaces/msg/Log", String: "std_msgs/msg/String",
         Float64MultiArray: "std_msgs/msg/Float64MultiArray",
         ParameterEvent: "rcl_interfaces/msg/ParameterEvent", JointState: "sensor_msgs/msg/JointState"}


class Recorder:
    """Controller stand-in (answers each sample with a torque) and raw recorder of every topic."""

    def __init__(self, ctx, tau=(0.0, 0.02)) -> None:
        self.node = rclpy.create_node("recorder", context=ctx)
        self.raw: list[tuple[str, type, int, bytes]] = []
        self.status: list[dict] = []
        self.timing: list[list[float]] = []
        self.samples = 0
        self.tau = list(tau)
        self._cmd = self.node.create_publisher(JointState, topics.COMMAND, qos.CONTROL)
        for topic, typ in RELIABLE_TOPICS.items():
            self.node.create_subscription(typ, topic, self._raw_cb(topic, typ), qos.RELIABLE, raw=True)
        self.node.create_subscription(JointState, topics.JOINT_STATES,
                                      self._raw_cb(topics.JOINT_STATES, JointState), qos.CONTROL, raw=True)
        self.node.create_subscription(JointState, topics.JOINT_STATES, self._on_sample, qos.CONTROL)
        self.node.create_subscription(String, topics.SAFETY_STATUS,
                                      lambda m: self.status.append(json.loads(m.data)), qos.RELIABLE)
        self.node.create_subscription(Float64MultiArray, BRIDGE_TIMING,
                                      lambda m: self.timing.append(list(m.data)), qos.RELIABLE)

    def _raw_cb(self, topic, typ):
        def cb(data: bytes) -> None:
            self.raw.append((topic, typ, self.node.get_clock().now().nanoseconds, bytes(data)))
        return cb

    def _on_sample(self, msg: JointState) -> None:
        self.samples += 1
        self._cmd.publish(command_to_joint_state(msg.header.stamp, self.tau))

    def write_bag(self, path) -> bytes:
        store = get_typestore(Stores.ROS2_JAZZY)
        with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
            conns = {}
            for topic, typ, ns, data in self.raw:
                if topic not in conns:
                    conns[topic] = w.add_connection(topic, TYPES[typ], typestore=store)
                w.write(conns[topic], ns, data)
        return b"".join(p.read_bytes() for p in path.rglob("*") if p.is_file())


def bridge(ctx, client, **params) -> CloudPendulumBridgeNode:
    params = {"experiment_time_s": 1.0, "record": True, "wait_for_graph_s": 5.0, **params}
    return CloudPendulumBridgeNode(client=client, context=ctx,
                                   parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])


def run(ctx, node, rec, timeout_s=10.0):
    ex = make_executor(ctx)
    ex.add_node(node)
    ex.add_node(rec.node)
    try:
        assert spin_until(ex, lambda: node.done, timeout_s)
        spin_until(ex, lambda: any(s.get("phase") == "stopped" for s in rec.status), 2.0)
        spin_until(ex, lambda: False, 0.2)       # let the last status / log lines arrive
    finally:
        ex.remove_node(node)
        node.destroy_node()
        ex.remove_node(rec.node)
        ex.shutdown(timeout_sec=1.0)


def test_graph_interface_status_timing_and_end_of_booking(ros, monkeypatch):
    monkeypatch.setenv("CLOUDPENDULUM_TOKEN", TOKEN)
    client = FakeClient(SimPlantConfig(), valid_tokens=(TOKEN,), robot="acrobot")
    rec = Recorder(ros)
    node = bridge(ros, client, experiment_type="Acrobot", cell_id=204)
    with CpuSteal() as steal:
        run(ros, node, rec)
    assert node.exit_code == 0 and node.loop.reason == "end_of_booking"
    final = [s for s in rec.status if s.get("source") == "cloudpendulum_bridge"][-1]
    assert final["phase"] == "stopped" and final["reason"] == "end_of_booking" and final["state"] == "stopped"
    assert final["video_url"].endswith(".mp4") and final["livestream_url"].startswith("https://")
    assert {s["phase"] for s in rec.status} >= {"running", "stopped"}
    # /joint_states answered by /command: the torque reached the plant, stamps are wall time
    taus = np.array([t[1:] for t in client.torque_log])
    assert np.count_nonzero(taus[:, 1] == 0.02) > 0 and tuple(taus[-1]) == (0.0, 0.0)
    t = np.array(rec.timing)
    assert t.shape[1] == len(TIMING_FIELDS) and len(t) == node.loop.iterations
    i = {k: j for j, k in enumerate(TIMING_FIELDS)}
    assert np.all(t[:, i["get_position_s"]] >= 0)
    assert abs(t[-1, i["stamp_s"]] - node.get_clock().now().nanoseconds * 1e-9) < 5.0
    with unless_host_stole(steal):      # wall-clock rates: the graph answers most samples in time
        assert np.count_nonzero(taus[:, 1] == 0.02) > 0.5 * len(taus)
        assert np.nanmedian(t[:, i["loop_dt_s"]]) < 0.005 and rec.samples > 150


def test_runtime_error_and_token_never_in_logs_status_or_bags(ros, monkeypatch, capfd, tmp_path):
    monkeypatch.setenv("CLOUDPENDULUM_TOKEN", TOKEN)
    client = FakeClient(SimPlantConfig(), valid_tokens=(TOKEN,), robot="acrobot", echo_token_in_errors=True,
                        fail_at={"set_torque": 0.3})
    rec = Recorder(ros)
    node = bridge(ros, client, experiment_type="Acrobot", experiment_time_s=3.0)
    run(ros, node, rec)
    assert node.exit_code == 1 and node.loop.reason == "server_error"
    assert "internal server error (token ***)" in node.loop.detail
    assert client.torque_log[-1][1:] == (0.0, 0.0) and client.stopped_by_client
    final = [s for s in rec.status if s.get("source") == "cloudpendulum_bridge"][-1]
    assert final["reason"] == "server_error" and final["state"] == "tripped" and final["video_url"]
    logs = [m for topic, _, _, m in rec.raw if topic == "/rosout"]
    assert any(b"server_error" in m for m in logs)                # the error was logged ...
    assert any(b"***" in m for m in logs)                         # ... masked
    bag = rec.write_bag(tmp_path / "bag")
    assert len(bag) > 1000 and b"internal server error" in bag
    out, err = capfd.readouterr()
    for where, text in (("bag", bag), ("stdout/stderr", (out + err).encode()),
                        ("status", json.dumps(rec.status).encode())):
        assert TOKEN.encode() not in text, f"token leaked into {where}"


def test_rejected_token_masked_and_start_failed(ros, monkeypatch, capfd, tmp_path):
    token_file = tmp_path / "token"
    token_file.write_text("tok-WRONG-0123456789\n")
    client = FakeClient(SimPlantConfig(), valid_tokens=(TOKEN,), echo_token_in_errors=True)
    rec = Recorder(ros)
    node = bridge(ros, client, token_file=str(token_file))
    run(ros, node, rec)
    assert node.loop.reason == "start_failed" and node.exit_code == 1
    out, err = capfd.readouterr()
    assert "invalid user token ***" in err
    assert b"tok-WRONG" not in rec.write_bag(tmp_path / "bag") and "tok-WRONG" not in out + err


def test_shutdown_hook_stops_the_experiment(ros, monkeypatch):
    monkeypatch.setenv("CLOUDPENDULUM_TOKEN", TOKEN)
    client = FakeClient(SimPlantConfig(), valid_tokens=(TOKEN,))
    rec = Recorder(ros, tau=(0.0, 0.03))
    node = bridge(ros, client, experiment_type="Acrobot", experiment_time_s=30.0)
    ex = make_executor(ros)
    ex.add_node(node)
    ex.add_node(rec.node)
    try:
        assert spin_until(ex, lambda: node.loop.iterations > 100, 10.0)
        node.on_shutdown()                                        # what run_nodes does on Ctrl-C
        spin_until(ex, lambda: any(s.get("reason") == "shutdown" for s in rec.status), 2.0)
    finally:
        ex.remove_node(node)
        node.destroy_node()
        ex.shutdown(timeout_sec=1.0)
    assert node.done and node.exit_code == 0 and node.loop.reason == "shutdown"
    assert client.torque_log[-1][1:] == (0.0, 0.0) and client.stopped_by_client
    assert any(s.get("reason") == "shutdown" and s.get("video_url") for s in rec.status)


def test_missing_client_node_reports_and_books_nothing(ros, monkeypatch, capfd):
    monkeypatch.setenv("CLOUDPENDULUM_TOKEN", TOKEN)
    node = CloudPendulumBridgeNode(context=ros)
    try:
        assert node.done and node.exit_code == 2 and "JupyterHub" in node.setup_error
    finally:
        node.destroy_node()
    assert "cloudpendulumclient" in capfd.readouterr().err
