"""The composed answer path: the bridge loop answering each sample with estimator -> controller
-> supervisor, on a virtual clock (``conftest.VirtualClock``: same result on any machine and
load); the dry run without a token; the fake client's replayed platform call times."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest
from conftest import VirtualClock

from dp_bringup.composed_node import ComposedConfig, build_chain
from dp_bringup.control_chain import ControlChain
from dp_estimator.estimator import EstimatorConfig, VelocityEstimator
from dp_hardware_bridge.cloudpendulum import BridgeConfig, BridgeLoop, CloudPendulumSession, Secret
from dp_hardware_bridge.cloudpendulum_node import client_token
from dp_hardware_bridge.fake_client import VALID_TOKEN, FakeClient, load_call_times
from dp_hardware_bridge.sim_plant import SimPlantConfig
from dp_hardware_bridge.supervisor import SafetySupervisor, SupervisorConfig
from dp_nmpc.interface import Diagnostics, Status

PERIOD_S = 0.0025


class ConstantController:
    """A stand-in controller: a constant torque; ``fail_at`` s: feedback raises from then on."""

    hold_start = 0

    def __init__(self, tau=(0.05, 0.0), fail_at: float = math.inf) -> None:
        self.tau, self.fail_at = np.array(tau), fail_at
        self.resets = self.prepares = self.feedbacks = 0

    def feedback(self, t, x):
        self.feedbacks += 1
        if t >= self.fail_at:
            raise RuntimeError("solver exploded")
        return self.tau.copy(), Diagnostics(Status.OK)

    def prepare(self):
        self.prepares += 1

    def step(self, t, x):
        return self.feedback(t, x)

    def reset(self):
        self.resets += 1

    def close(self):
        pass

    def record(self):
        return None


def dry_run(chain: ControlChain, clock: VirtualClock, robot: str = "pendubot", booking_s: float = 0.5,
            client: FakeClient | None = None, on_sample=None, before_run=None, **cfg):
    """One booking of the composed chain through BridgeLoop and the fake client on ``clock``."""
    client = client or FakeClient(SimPlantConfig(), robot=robot, monotonic=clock.monotonic,
                                  sleep=clock.sleep)
    config = BridgeConfig(**{"experiment_type": robot.capitalize(), "experiment_time_s": booking_s,
                             "record": False, "control_period_s": PERIOD_S, **cfg})
    session = CloudPendulumSession(client, Secret(VALID_TOKEN), config, monotonic=clock.monotonic,
                                   wall_ns=clock.time_ns)
    answered: list[tuple[np.ndarray, int]] = []

    def source(r, deadline):
        if on_sample is not None:
            on_sample(r)
        out = chain.answer(r.stamp_ns, r.q, r.dq, r.tau)
        if out is not None:
            answered.append((out[0].copy(), out[1]))
        return out

    loop = BridgeLoop(session, source, on_tick=lambda d: chain.after_send(),
                      on_live=lambda r: chain.go_live(), sleep=clock.sleep)
    if before_run is not None:
        before_run(loop)
    loop.run()
    return loop, client, answered


def _chain(clock: VirtualClock, controller, robot: str = "pendubot") -> ControlChain:
    sup = SafetySupervisor(SupervisorConfig(robot=robot, control_period_s=PERIOD_S))
    return ControlChain(VelocityEstimator(EstimatorConfig()), controller, sup,
                        wall_s=lambda: clock.time_ns() * 1e-9)


@pytest.mark.closed_loop
def test_composed_chain_answers_every_sample_like_the_pieces_called_directly():
    """The shipped controller through the bridge loop on a virtual clock: every sample answered
    in time, the torques identical to estimator + controller + supervisor called by hand on the
    same readings, and the pendubot swung up (the fake cell's true state)."""
    clock = VirtualClock()
    wall = lambda: clock.time_ns() * 1e-9            # noqa: E731
    # Without the startup identification: its worker thread finishes at a wall time of its own.
    cc = ComposedConfig(robot="pendubot", recovery=True, startup=False)
    chain, ref = build_chain(cc, PERIOD_S, wall_s=wall)
    readings: list = []
    booking = ref.duration_s + 0.5
    try:
        loop, client, answered = dry_run(chain, clock, booking_s=booking, on_sample=readings.append)
    finally:
        chain.controller.close()
    assert loop.reason == "end_of_booking" and loop.live
    # every sample answered, in time (the chain runs inside the sample's own iteration)
    assert chain.answers == loop.iterations == len(readings) == len(answered)
    assert loop.stale == 0 and chain.errors == 0 and chain.rejected == 0
    lat = np.array(loop.latencies_s)
    assert np.all(np.isfinite(lat)) and loop.timing_summary()["not_fresh"] == 0
    # the same pieces, called directly on the recorded readings
    direct, _ = build_chain(cc, PERIOD_S, wall_s=wall)
    est, ctrl, sup = direct.estimator, direct.controller, direct.supervisor
    live_from = loop.live_iteration
    try:
        for k, r in enumerate(readings):
            t = r.stamp_ns * 1e-9
            q, dq = est.update(t, r.q, r.dq, r.tau)
            assert not sup.on_state(t, q, dq, t)
            if k == live_from:
                ctrl.reset()
            if k >= live_from:
                u, d = ctrl.feedback(t, np.concatenate([q, dq]))
            else:
                u, d = np.zeros(2), None
            tau = sup.on_command(t, u, t)
            if d is not None:
                ctrl.prepare()
            np.testing.assert_array_equal(tau, answered[k][0], err_msg=f"sample {k}")
            assert answered[k][1] == r.stamp_ns
    finally:
        ctrl.close()
    # the torques reached the cell: zero on the passive elbow, zero last; the pendubot is upright
    taus = np.array([t[1:] for t in client.torque_log])
    assert np.all(taus[:, 1] == 0.0) and taus[-1].tolist() == [0.0, 0.0]
    x = client.plant.x
    assert abs(math.remainder(x[0] - math.pi, 2 * math.pi)) < 0.2
    assert abs(math.remainder(x[1], 2 * math.pi)) < 0.2


@pytest.mark.unit
def test_zero_torque_until_live_then_the_controller_from_a_reset():
    clock = VirtualClock()
    ctrl = ConstantController()
    chain = _chain(clock, ctrl)
    loop, client, answered = dry_run(chain, clock, booking_s=0.3)
    assert loop.reason == "end_of_booking" and ctrl.resets == 1
    live = loop.live_iteration
    assert live > 0 and all(not a[0].any() for a in answered[:live])   # warm-up: zero, no controller
    assert all(a[0].tolist() == [0.05, 0.0] for a in answered[live:])
    assert ctrl.feedbacks == ctrl.prepares == len(answered) - live
    assert [t[1:] for t in client.torque_log][-1] == (0.0, 0.0)


@pytest.mark.unit
@pytest.mark.parametrize("exit_path", ["end_of_booking", "requested", "server_error", "velocity_abort",
                                       "estimator_exception", "controller_exception"])
def test_every_exit_path_ends_in_zero_torque(exit_path):
    clock = VirtualClock()
    ctrl = ConstantController(fail_at=math.inf)
    chain = _chain(clock, ctrl)
    kw: dict = {}
    client = FakeClient(SimPlantConfig(), robot="pendubot", monotonic=clock.monotonic, sleep=clock.sleep,
                        fail_at={"get_velocity": 0.2} if exit_path == "server_error" else None)
    if exit_path == "controller_exception":
        ctrl.fail_at = clock.t + 0.2                 # feedback raises from 0.2 s on: zero, loop goes on
    if exit_path == "velocity_abort":
        kw["velocity_abort_rad_s"] = 0.5
        ctrl.tau = np.array([0.13, 0.0])
    if exit_path == "estimator_exception":
        real, t_fail = chain.estimator.update, clock.t + 0.2

        def update(t, *a):
            if t > t_fail:
                raise FloatingPointError("estimator diverged")
            return real(t, *a)

        chain.estimator.update = update
    t_stop = clock.t + 0.2

    def before_run(loop):
        if exit_path == "requested":
            clock.call_at(t_stop, loop.request_stop)

    loop, client, answered = dry_run(chain, clock, booking_s=0.5, client=client, before_run=before_run, **kw)
    want = {"end_of_booking": "end_of_booking", "requested": "requested", "server_error": "server_error",
            "velocity_abort": "velocity_abort", "estimator_exception": "exception",
            "controller_exception": "end_of_booking"}[exit_path]
    assert loop.reason == want, loop.detail
    assert client.torque_log and client.torque_log[-1][1:] == (0.0, 0.0)
    assert client.calls.get("stop_experiment") == 1
    if exit_path == "controller_exception":
        assert chain.errors > 0 and answered[-1][0].tolist() == [0.0, 0.0]
        sent = np.array([t[1:] for t in client.torque_log])
        assert np.any(sent[:, 0] == 0.05)           # it did send before the failure


@pytest.mark.unit
def test_a_trip_zeroes_the_torque_whatever_the_controller_says():
    clock = VirtualClock()
    ctrl = ConstantController(tau=(0.05, 0.0))
    sup = SafetySupervisor(SupervisorConfig(robot="pendubot", control_period_s=PERIOD_S,
                                            soft_velocity_rad_s=0.2, trip_velocity_rad_s=0.3))
    chain = ControlChain(VelocityEstimator(EstimatorConfig()), ctrl, sup,
                         wall_s=lambda: clock.time_ns() * 1e-9)
    loop, client, answered = dry_run(chain, clock, booking_s=1.0)
    assert sup.tripped
    k = next(i for i, a in enumerate(answered) if not a[0].any() and i >= loop.live_iteration)
    assert all(not a[0].any() for a in answered[k:])


@pytest.mark.unit
def test_fake_client_needs_no_token(monkeypatch):
    monkeypatch.delenv("CLOUDPENDULUM_TOKEN", raising=False)
    monkeypatch.delenv("DP_FAKE_CLIENT", raising=False)
    from dp_hardware_bridge import fake_client

    dry = fake_client.Client()                       # what client_module builds for a dry run
    tok = client_token(dry)
    assert tok.reveal() == dry.dry_run_token
    dry.start_experiment(tok.reveal(), "Pendubot", 1.0)
    # a user's real token in the environment is not refused by the dry run either
    monkeypatch.setenv("CLOUDPENDULUM_TOKEN", "a-real-token-0123456789")
    assert client_token(fake_client.Client()).reveal() == "a-real-token-0123456789"
    fake_client.Client().start_experiment("a-real-token-0123456789", "Pendubot", 1.0)
    # the real client has no dry-run token: still an error naming the variable
    monkeypatch.delenv("CLOUDPENDULUM_TOKEN")
    from dp_hardware_bridge.cloudpendulum import TokenError

    with pytest.raises(TokenError, match="CLOUDPENDULUM_TOKEN"):
        client_token(object())


@pytest.mark.unit
def test_cli_fake_client_composed_by_default_and_call_times(tmp_path, monkeypatch):
    from dp_bringup import cli
    from dp_bringup.graph import node_specs

    monkeypatch.delenv("DP_FAKE_CLIENT", raising=False)
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="cmd")
    cli._hardware_parser(sub)
    base = ["hardware", "--robot", "pendubot", "--fake-client", "--duration", "5", "--run-dir"]
    opts, _ = cli.options_from_args(p.parse_args([*base, str(tmp_path / "a")]))
    assert opts.composed and "DP_FAKE_CLIENT" not in opts.extra_env
    specs = node_specs(opts)
    assert [s.name for s in specs] == ["cloudpendulum_bridge"]
    assert specs[0].module == "dp_bringup.composed_node"
    assert specs[0].params["client_module"] == "dp_hardware_bridge.fake_client"
    assert specs[0].params["chain.robot"] == "pendubot" and "token_file" not in specs[0].params
    opts, _ = cli.options_from_args(p.parse_args([*base, str(tmp_path / "b"), "--separate-processes",
                                                  "--fake-call-times", "cell202"]))
    assert not opts.composed and '"call_times": "cell202"' in opts.extra_env["DP_FAKE_CLIENT"]
    assert [s.name for s in node_specs(opts)][0] == "cloudpendulum_bridge" and len(node_specs(opts)) == 5
    with pytest.raises(SystemExit, match="needs --fake-client"):
        cli.options_from_args(p.parse_args(["hardware", "--robot", "pendubot", "--fake-call-times",
                                            "cell202", "--run-dir", str(tmp_path / "c")]))


@pytest.mark.unit
def test_replayed_call_times_are_the_platforms():
    seqs = load_call_times("cell202")
    p50 = {k: float(np.median(v)) * 1e3 for k, v in seqs.items()}
    assert p50["get_position"] == pytest.approx(0.24, abs=0.005)
    assert p50["get_velocity"] == pytest.approx(0.21, abs=0.005)
    assert p50["set_torque"] == pytest.approx(0.35, abs=0.005)
    assert 0.04 < seqs["set_torque"].max() < 0.05 and len(seqs["get_position"]) == 6312
    with pytest.raises(ValueError, match="call_times 'cell999'"):
        load_call_times("cell999")
    # on a virtual clock each request takes exactly the recorded duration, in order
    clock = VirtualClock()
    client = FakeClient(SimPlantConfig(), robot="pendubot", call_times="cell202",
                        monotonic=clock.monotonic, sleep=clock.sleep)
    chain = _chain(clock, ConstantController())
    readings: list = []
    loop, _, _ = dry_run(chain, clock, booking_s=0.3, client=client, on_sample=readings.append)
    got = np.array([r.durations for r in readings])
    n = len(readings)
    np.testing.assert_allclose(got[:, 0], seqs["get_position"][:n], atol=1e-9)
    np.testing.assert_allclose(got[:, 1], seqs["get_velocity"][:n], atol=1e-9)
    np.testing.assert_allclose(got[:, 2], seqs["get_torque"][:n], atol=1e-9)
    # the bridge counts the samples whose own requests left no time for a fresh answer
    tails = seqs["get_position"][:n] / 2 + seqs["get_velocity"][:n] + seqs["get_torque"][:n]
    summary = loop.timing_summary()
    assert summary["platform_left_no_time"] == int(np.count_nonzero(tails >= 0.6 * PERIOD_S))
    assert summary["iterations"] == n and summary["not_fresh_with_time"] <= summary["not_fresh"]
    # the worst answers, located at their samples' stamps (s since the first one), worst first
    worst = summary["latency_worst"]
    lat_ms = np.array(loop.latencies_s) * 1e3
    stamps = np.array([r.stamp_ns for r in readings]) * 1e-9
    assert len(worst) == 5 and worst[0][1] == pytest.approx(summary["latency_max_ms"], abs=1e-3)
    assert [w[1] for w in worst] == sorted((w[1] for w in worst), reverse=True)
    for t_s, v_ms in worst:
        i = int(np.argmin(np.abs(stamps - stamps[0] - t_s)))
        assert abs(stamps[i] - stamps[0] - t_s) < 1e-4 and lat_ms[i] == pytest.approx(v_ms, abs=1e-3)


def _composed_node(ctx, client, **params):
    from rclpy.parameter import Parameter

    from dp_bringup.composed_node import ComposedBridgeNode

    params = {"experiment_time_s": 1.0, "record": False, "wait_for_graph_s": 0.0,
              "experiment_type": "Pendubot", **params}
    return ComposedBridgeNode(client=client, context=ctx,
                              parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])


def _run_to_the_end(ctx, node, mon, executor=None) -> None:
    """Spin ``node`` (the composed bridge) and ``mon`` until the booking ends, 0.5 s more for the
    last messages, then shut the node down as ``run_nodes`` does."""
    from dp_msgs_py.runtime import make_executor, spin_until

    ex = executor or make_executor(ctx)
    for n in (node, mon):
        if n not in ex.get_nodes():
            ex.add_node(n)
    try:
        assert spin_until(ex, lambda: node.done, 30.0)
        spin_until(ex, lambda: False, 0.5)
    finally:
        node.on_shutdown()
        ex.remove_node(node)
        node.destroy_node()
        ex.remove_node(mon)
        ex.shutdown(timeout_sec=1.0)


@pytest.mark.ros
@pytest.mark.closed_loop
@pytest.mark.parametrize("publisher", ["inline", "thread"])
def test_composed_node_publishes_the_graph_topics_and_ends_with_zero(ros, monkeypatch, publisher):
    """In-process, wall clock (no timing asserted): the topics of the separate nodes appear, the
    last /command is zero, the booking ends normally, no token needed; published by the loop
    thread or by a publisher thread (the default, a child process, has its own test below)."""
    import rclpy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, String

    from dp_msgs_py import qos, topics

    monkeypatch.delenv("CLOUDPENDULUM_TOKEN", raising=False)
    client = FakeClient(SimPlantConfig(), robot="pendubot")
    node = _composed_node(ros, client, **{"chain.publisher": publisher})
    assert node.loop is not None and node.chain is not None, node.setup_error
    assert (node._monitor_thread is not None) == (publisher == "thread")
    mon = rclpy.create_node("monitor", context=ros)
    got: dict[str, list] = {t: [] for t in (topics.JOINT_STATES, topics.STATE, topics.NMPC_COMMAND,
                                            topics.COMMAND)}
    for t in got:
        mon.create_subscription(JointState, t, got[t].append, qos.CONTROL)
    diag: list = []
    status: list = []
    mon.create_subscription(Float64MultiArray, topics.NMPC_DIAGNOSTICS, diag.append, qos.RELIABLE)
    mon.create_subscription(String, topics.SAFETY_STATUS, status.append, qos.RELIABLE)
    _run_to_the_end(ros, node, mon)
    assert node.exit_code == 0 and node.loop.reason == "end_of_booking"
    assert all(got[t] for t in got) and diag, {t: len(v) for t, v in got.items()}
    assert list(got[topics.COMMAND][-1].effort) == [0.0, 0.0]
    assert all(m.effort[1] == 0.0 for m in got[topics.COMMAND])          # passive elbow: exactly 0
    assert client.torque_log[-1][1:] == (0.0, 0.0) and client.calls["stop_experiment"] == 1
    final = [json.loads(m.data) for m in status if '"cloudpendulum_bridge"' in m.data][-1]
    assert final["timing"]["iterations"] == node.loop.iterations


@pytest.mark.ros
@pytest.mark.closed_loop
def test_a_publishing_error_never_reaches_the_loop(ros, monkeypatch):
    """Inline publishing that raises on every sample: the booking still runs to its end, every
    sample answered, zero torque last; the failures are counted."""
    from dp_msgs_py.runtime import make_executor, spin_until

    monkeypatch.delenv("CLOUDPENDULUM_TOKEN", raising=False)
    client = FakeClient(SimPlantConfig(), robot="pendubot")
    node = _composed_node(ros, client, **{"chain.publisher": "inline"})
    assert node.loop is not None, node.setup_error

    def broken(s):
        raise RuntimeError("middleware gone")

    monkeypatch.setattr(node, "_publish_sample", broken)
    ex = make_executor(ros)
    ex.add_node(node)
    try:
        assert spin_until(ex, lambda: node.done, 30.0)
    finally:
        node.on_shutdown()
        ex.remove_node(node)
        node.destroy_node()
        ex.shutdown(timeout_sec=1.0)
    assert node.exit_code == 0 and node.loop.reason == "end_of_booking"
    assert node.chain.answers == node.loop.iterations > 100
    assert node._publish_errors >= node.loop.iterations
    assert client.torque_log[-1][1:] == (0.0, 0.0) and client.calls["stop_experiment"] == 1


@pytest.mark.ros
def test_composed_node_books_nothing_when_the_reference_is_for_another_model(ros):
    from dp_model import shipped_params_path

    client = FakeClient(SimPlantConfig(), robot="pendubot")
    node = _composed_node(ros, client, **{"chain.params_file": str(shipped_params_path("cell202"))})
    try:
        assert node.done and node.exit_code == 2 and node.loop is None
        assert "params_sha256" in node.setup_error
        assert "start_experiment" not in client.calls
    finally:
        node.on_shutdown()
        node.destroy_node()


@pytest.mark.unit
def test_publisher_pipe_drops_frames_when_full_and_refuses_oversized_ones():
    """The loop's end of ``chain.publisher: process`` never blocks: a pipe nobody reads fills
    and further frames are dropped and counted; a frame over one atomic write is handed back."""
    import os

    from dp_bringup.publisher_process import FRAME_MAX, PublisherProcess, frame

    r, w = os.pipe()
    os.set_blocking(w, False)
    pp = PublisherProcess(proc=None, fd=w)          # type: ignore[arg-type]: no child needed
    small = frame([(1, (0.0, 0.0))], [[0.0] * 4])
    try:
        for _ in range(100_000 // len(small) + 100):  # more than a 64-KiB pipe holds
            assert pp.send(small)
        assert pp.dropped > 0 and pp.frames * len(small) <= 1 << 20
        big = frame([("x" * FRAME_MAX,)], [])
        assert len(big) > FRAME_MAX and not pp.send(big)
        # what was written is whole frames, in order
        data = b""
        while True:
            try:
                data += os.read(r, 1 << 16)
            except BlockingIOError:
                break
            if len(data) >= pp.frames * len(small):
                break
        assert data == small * pp.frames
    finally:
        os.close(r)
        os.close(w)


@pytest.mark.ros
@pytest.mark.closed_loop
def test_process_publisher_publishes_what_the_loop_answered(monkeypatch):
    """``chain.publisher: process``: a child process publishes the graph topics from the loop's
    pipe (discovery on localhost: the child is another participant); the samples arrive with
    the loop's stamps, the child exits cleanly with nothing dropped, the last /command is zero."""
    import rclpy
    from rclpy.context import Context
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, String

    from dp_msgs_py import qos, topics
    from dp_msgs_py.runtime import make_executor, spin_until

    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.delenv("CLOUDPENDULUM_TOKEN", raising=False)
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        mon = rclpy.create_node("monitor", context=ctx)
        got: dict[str, list] = {t: [] for t in (topics.JOINT_STATES, topics.STATE, topics.COMMAND)}
        deep = rclpy.qos.QoSProfile(depth=5000, reliability=qos.CONTROL.reliability)
        for t in got:
            mon.create_subscription(JointState, t, got[t].append, deep)
        diag: list = []
        status: list = []
        mon.create_subscription(Float64MultiArray, topics.NMPC_DIAGNOSTICS, diag.append, qos.RELIABLE)
        mon.create_subscription(String, topics.SAFETY_STATUS, status.append, qos.RELIABLE)
        client = FakeClient(SimPlantConfig(), robot="pendubot")
        # the child waits (up to 2 s of wait_for_graph_s) until the monitor has matched it
        node = _composed_node(ctx, client, **{"chain.publisher": "process", "wait_for_graph_s": 2.0})
        assert node.loop is not None and node._pubproc is not None, node.setup_error
        pp = node._pubproc
        ex = make_executor(ctx)
        ex.add_node(mon)

        def matched() -> bool:     # the monitor has discovered the child's writer too
            return any(i.node_name == "composed_publisher"
                       for i in mon.get_publishers_info_by_topic(topics.JOINT_STATES))

        assert spin_until(ex, matched, 10.0)
        spin_until(ex, lambda: False, 0.3)
        _run_to_the_end(ctx, node, mon, ex)
    finally:
        rclpy.try_shutdown(context=ctx)
    n = node.loop.iterations
    assert node.exit_code == 0 and node.loop.reason == "end_of_booking"
    assert pp.proc.returncode == 0 and pp.dropped == 0 and pp.frames >= n
    js = got[topics.JOINT_STATES]
    assert 0.9 * n <= len(js) <= n, (len(js), n)
    stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in js]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    assert diag and got[topics.STATE]
    # the zero /command of the parent comes after the child has published its last one
    assert list(got[topics.COMMAND][-1].effort) == [0.0, 0.0]
    assert all(m.effort[1] == 0.0 for m in got[topics.COMMAND])
    final = [json.loads(m.data) for m in status if '"cloudpendulum_bridge"' in m.data][-1]
    assert final["timing"]["iterations"] == n


@pytest.mark.ros
@pytest.mark.closed_loop
def test_a_dead_publisher_process_falls_back_to_inline_publishing(ros, monkeypatch):
    """The publisher child killed before the booking: the loop still answers every sample, the
    node notices the broken pipe and publishes the rest itself; zero torque last."""
    import rclpy
    from sensor_msgs.msg import JointState

    from dp_msgs_py import qos, topics

    monkeypatch.delenv("CLOUDPENDULUM_TOKEN", raising=False)
    client = FakeClient(SimPlantConfig(), robot="pendubot")
    node = _composed_node(ros, client, **{"chain.publisher": "process"})
    assert node._pubproc is not None, node.setup_error
    child = node._pubproc.proc
    child.kill()
    child.wait()
    mon = rclpy.create_node("monitor", context=ros)
    js: list = []
    mon.create_subscription(JointState, topics.JOINT_STATES, js.append, qos.CONTROL)
    _run_to_the_end(ros, node, mon)
    assert node.exit_code == 0 and node.loop.reason == "end_of_booking"
    assert node._pubproc is None and node.chain.answers == node.loop.iterations > 100
    assert js and node._publish_errors == 0
    assert client.torque_log[-1][1:] == (0.0, 0.0) and client.calls["stop_experiment"] == 1


@pytest.mark.unit
def test_the_benchmark_finds_the_moments_most_runs_answer_late_at():
    """benchmarks/realtime_path.py: the runs' worst answers binned by time (+-25 ms), each run
    counted once per bin; the bins most runs share come first, printed in time order."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from realtime_path import worst_answer_times

    runs = [{"latency_worst": [[0.838, 9.0], [0.857, 8.0], [2.051, 7.0], [5.1, 4.0]]},
            {"latency_worst": [[0.853, 9.0], [2.055, 6.0], [7.3, 5.0]]},
            {"latency_worst": [[0.85, 3.0], [3.0, 2.0]]},
            {"latency_worst": []}, {}]
    assert worst_answer_times(runs) == [(0.85, 3), (2.05, 2), (3.0, 1), (5.1, 1)]
    assert worst_answer_times(runs, top=1) == [(0.85, 3)]
    assert worst_answer_times([]) == []
