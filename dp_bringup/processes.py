"""Run the graph as one process per node, each through its console script with ``--ros-args``.

Children get the whole environment (the ROS wheels re-exec needs ``LD_LIBRARY_PATH``) plus the
run's ``ROS_DOMAIN_ID`` and ``ROS_AUTOMATIC_DISCOVERY_RANGE`` (LOCALHOST unless set), their own
process group (a terminal Ctrl-C reaches only this parent, which then stops them in order) and
``PR_SET_PDEATHSIG`` = SIGTERM (they stop if this parent dies). Their output goes to
``<run>/logs/<node>.log``.

Start: the recorder first (its own process, so a crash of any node still leaves a closed bag),
the plant, estimator, supervisor and reference server once the recorder's subscriptions are in
the graph, the NMPC last (in lock-step nothing advances before its first command).
Stop (end of the run = the plant exits; Ctrl-C; SIGTERM; any node exiting early): SIGINT to the
supervisor (its last ``/command`` is zero), then to the NMPC and the other nodes, the recorder
last; SIGKILL after a grace period.

Real time (``opts.lockstep`` false, ``opts.realtime_priority`` N > 0): every node process gets
``DP_REALTIME_PRIORITY=N`` (``run_nodes`` raises the whole process, DDS threads included, before
``rclpy.init``, falls back to nice / normal and logs it, and freezes the GC), the plant's loop
thread runs at N too, and the recorder (not in the control path; ``dp-record`` does not read the
variable, so it is started under SCHED_FIFO N - 10, at least 1, where permitted): above other
work on the machine, below the control path.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from .graph import NodeSpec, SimOptions, default_domain_id
from .inprocess import RunResult, stop_signals

GRACE_S = 5.0


def executable(name: str) -> str:
    """The console script next to this interpreter (the venv), else on PATH."""
    here = Path(sys.executable).parent / name
    if here.exists():
        return str(here)
    found = shutil.which(name)
    if found is None:
        raise FileNotFoundError(f"console script '{name}' not found (is the project installed?)")
    return found


def child_env(domain_id: int) -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "OFF":   # OFF only works inside one process
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONUNBUFFERED"] = "1"
    return env


def child_priority_env(env: dict[str, str], opts: SimOptions, name: str) -> dict[str, str]:
    """``env`` with ``DP_REALTIME_PRIORITY`` for node ``name`` (module docstring)."""
    out = dict(env)
    out.pop("DP_REALTIME_PRIORITY", None)
    prio = opts.effective_realtime_priority
    if prio > 0:
        out["DP_REALTIME_PRIORITY"] = str(max(1, prio - 10) if name == "recorder" else prio)
    return out


def _die_with_parent() -> None:
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


class Child:
    def __init__(self, name: str, argv: list[str], env: dict[str, str], log_dir: Path,
                 fifo_priority: int = 0) -> None:
        """``fifo_priority`` > 0: the child starts under SCHED_FIFO at it if permitted (set
        between fork and exec, for processes that do not read ``DP_REALTIME_PRIORITY``)."""
        self.name = name
        self.argv = argv
        log_dir.mkdir(parents=True, exist_ok=True)
        self.log_path = log_dir / f"{name}.log"
        self._log = self.log_path.open("wb")

        def preexec() -> None:
            _die_with_parent()
            if fifo_priority > 0:
                try:
                    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
                except OSError:
                    pass

        self.proc = subprocess.Popen(argv, env=env, stdout=self._log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, process_group=0,
                                     preexec_fn=preexec)
        self.pid = self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def interrupt(self) -> None:
        if self.alive():
            self.proc.send_signal(signal.SIGINT)

    def wait(self, timeout_s: float) -> int:
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()

    def close(self) -> None:
        self._log.close()

    def tail(self, n: int = 15) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""


def run_processes(opts: SimOptions, specs: list[NodeSpec], run_dir: Path,
                  meta: dict[str, Any] | None = None,
                  progress: Callable[[float], None] | None = None,
                  wall_timeout_s: float = 0.0,
                  on_started: Callable[[dict[str, Child]], None] | None = None) -> RunResult:
    """Spawn ``specs`` (+ ``dp-record``), watch them, stop them in order. ``on_started`` gets the
    children once the NMPC has been spawned (tests use it to interrupt mid-run)."""
    import json

    import rclpy
    from rclpy.context import Context
    from rosgraph_msgs.msg import Clock as ClockMsg
    from sensor_msgs.msg import JointState

    from dp_msgs_py import qos, time_to_ns, topics
    from dp_msgs_py.runtime import make_executor, spin_until

    domain = opts.domain_id if opts.domain_id is not None else default_domain_id()
    env = {**child_env(domain), **opts.extra_env}
    os.environ["ROS_DOMAIN_ID"] = env["ROS_DOMAIN_ID"]
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = env["ROS_AUTOMATIC_DISCOVERY_RANGE"]
    log_dir = run_dir / "logs"
    children: dict[str, Child] = {}
    t_wall = time.monotonic()
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain)
    from rclpy.node import Node

    monitor = Node("bringup_monitor", context=ctx)
    ex = make_executor(ctx)
    ex.add_node(monitor)
    sim = {"t0": None, "t": 0.0}

    def on_time(ns: int) -> None:
        if sim["t0"] is None:
            sim["t0"] = ns
        sim["t"] = (ns - sim["t0"]) * 1e-9

    if opts.lockstep:
        monitor.create_subscription(ClockMsg, topics.CLOCK, lambda m: on_time(time_to_ns(m.clock)), qos.CLOCK)
    else:
        monitor.create_subscription(JointState, topics.JOINT_STATES,
                                    lambda m: on_time(time_to_ns(m.header.stamp)), qos.CONTROL)
    reason, error = "duration", None

    def spawn(name: str, argv: list[str]) -> Child:
        cenv = child_priority_env(env, opts, name)
        fifo = int(cenv.get("DP_REALTIME_PRIORITY", "0")) if name == "recorder" else 0
        c = Child(name, argv, cenv, log_dir, fifo_priority=fifo)
        children[name] = c
        return c

    def nodes_of(topic: str, pubs: bool) -> set[str]:
        infos = (monitor.get_publishers_info_by_topic(topic) if pubs
                 else monitor.get_subscriptions_info_by_topic(topic))
        return {i.node_name for i in infos}

    with stop_signals() as flag:
        try:
            if opts.record and opts.bag_dir is not None:
                rec_argv = [executable("dp-record"), "-o", str(opts.bag_dir),
                            "--meta", json.dumps(meta or {}, default=str), "--ros-args", "-r",
                            "__node:=recorder"]
                spawn("recorder", rec_argv)
                if not spin_until(ex, lambda: flag["stop"] or not children["recorder"].alive()
                                  or "recorder" in nodes_of(topics.COMMAND, pubs=False), 60.0):
                    raise RuntimeError("the recorder did not appear in the graph within 60 s")
            for s in specs:
                if s.name == "nmpc":
                    need = {topics.JOINT_STATES: specs[0].name, topics.STATE: "estimator",
                            topics.COMMAND: "safety_supervisor"}
                    # (a node that already exited, e.g. a bridge without a token, ends the wait)
                    spin_until(ex, lambda need=need: flag["stop"] or any(
                        not c.alive() for c in children.values()) or all(
                        n in nodes_of(t, pubs=True) for t, n in need.items()), 60.0)
                cmd = [sys.executable, "-m", s.module] if s.module else [executable(s.executable)]
                spawn(s.name, [*cmd, *s.ros_args()])
            if on_started is not None:
                on_started(children)
            last_progress = 0.0
            while True:
                if flag["stop"]:
                    reason = "interrupted"
                    break
                plant = children[specs[0].name]
                if not plant.alive():
                    reason = "duration" if plant.proc.returncode == 0 else "crashed"
                    if reason == "crashed":
                        error = f"{plant.name} exited with {plant.proc.returncode}:\n{plant.tail()}"
                    break
                dead = [c for c in children.values() if not c.alive()]
                if dead:
                    reason = "crashed"
                    error = "; ".join(f"{c.name} exited with {c.proc.returncode}:\n{c.tail()}" for c in dead)
                    break
                if wall_timeout_s and time.monotonic() - t_wall > wall_timeout_s:
                    reason = "timeout"
                    break
                ex.spin_once(timeout_sec=0.05)
                if progress is not None and time.monotonic() - last_progress > 0.1:
                    last_progress = time.monotonic()
                    progress(sim["t"])
        except Exception as e:  # noqa: BLE001
            reason, error = "crashed", f"{type(e).__name__}: {e}"
        finally:
            codes = stop_children(children)
            ex.remove_node(monitor)
            monitor.destroy_node()
            ex.shutdown(timeout_sec=1.0)
            rclpy.try_shutdown(context=ctx)
    return RunResult(reason, opts.bag_dir if "recorder" in children else None, sim["t"],
                     time.monotonic() - t_wall, {"exit_codes": codes,
                                                  "pids": {n: c.pid for n, c in children.items()}}, error)


def stop_children(children: dict[str, Child]) -> dict[str, int]:
    """Supervisor first (zero torque), then the NMPC and the others, the recorder last."""
    order = ["safety_supervisor", "nmpc", "cloudpendulum_bridge", "sim_plant", "estimator",
             "reference_server"]
    order += [n for n in children if n not in order and n != "recorder"]
    codes: dict[str, int] = {}
    for i, name in enumerate(order):
        c = children.get(name)
        if c is None:
            continue
        c.interrupt()
        if i == 0:
            codes[name] = c.wait(GRACE_S)
            time.sleep(0.1)                  # let the zero /command reach plant and recorder
    for name in order:
        if name in children:
            codes[name] = children[name].wait(GRACE_S)
    time.sleep(0.1)                          # the last events reach the recorder
    if "recorder" in children:
        children["recorder"].interrupt()
        codes["recorder"] = children["recorder"].wait(30.0)
    for c in children.values():
        c.close()
    return codes
