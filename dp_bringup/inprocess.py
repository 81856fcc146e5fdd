"""Run the graph in this process: every node (and the recorder) on one events executor.

Shutdown (end of the run, Ctrl-C, SIGTERM, or an exception in a callback) is ordered: the
supervisor publishes a zero ``/command`` and leaves together with the NMPC (so nothing
non-zero can follow), the executor spins briefly so the plant and the recorder receive it, then
the other nodes stop and the bag is closed.

Real time (``opts.lockstep`` false, ``opts.realtime_priority`` > 0): the calling thread, which
runs the executor (every callback of every node), gets ``set_thread_priority`` before
``rclpy.init`` (so the DDS threads created there inherit it) and its old priority back at the end;
the plant's loop thread gets the same priority (its ``realtime_priority`` parameter).  In real
time the run is under ``GcControl`` (heap frozen once the nodes are built, young generations
collected once the current sample is answered) and the interpreter's GIL switch interval is
``REALTIME_SWITCH_INTERVAL_S`` (the plant loop thread waits at most that long for the executor
thread to hand over the GIL; the default 5 ms would delay a due tick by up to 5 ms).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .graph import NodeSpec, SimOptions, default_domain_id

#: Wall seconds the executor keeps spinning after the zero command / before closing the bag.
DRAIN_S = 0.15
#: sys.setswitchinterval during an in-process real-time run.
REALTIME_SWITCH_INTERVAL_S = 0.0002


@dataclass
class RunResult:
    """What a run did: ``reason`` is duration, exception, interrupted, crashed or timeout."""

    reason: str
    bag_dir: Path | None
    sim_time_s: float
    wall_time_s: float
    counters: dict[str, Any] = field(default_factory=dict)
    error: str | None = None


@contextmanager
def stop_signals():
    """SIGINT/SIGTERM set a flag (main thread only); restored afterwards."""
    flag = {"stop": False, "signal": None}
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def handler(signum, frame):
        flag["stop"], flag["signal"] = True, signum

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield flag
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _spin_for(ex, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        ex.spin_once(timeout_sec=0.01)


def run_in_process(opts: SimOptions, specs: list[NodeSpec], meta: dict[str, Any] | None = None,
                   progress: Callable[[float], None] | None = None,
                   wall_timeout_s: float = 0.0) -> RunResult:
    """Compose ``specs`` (+ a recorder into ``opts.bag_dir``) in one process and run to the end."""
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from dp_msgs_py.runtime import (
        GcControl,
        make_executor,
        restore_thread_priority,
        set_thread_priority,
    )

    from .record import Recorder

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    realtime = not opts.lockstep
    prio_prev = None
    switch_prev = sys.getswitchinterval()
    if opts.effective_realtime_priority > 0:
        what, prio_prev = set_thread_priority(opts.effective_realtime_priority)
        print(f"[dp-bringup] executor thread: {what}", flush=True)
    gc_ctl = GcControl() if realtime else None
    ctx = Context()
    domain = opts.domain_id if opts.domain_id is not None else default_domain_id()
    rclpy.init(context=ctx, domain_id=domain)
    nodes: dict[str, Any] = {}
    rec = None
    ex = None
    reason, error = "duration", None
    t_wall = time.monotonic()
    with stop_signals() as flag:
        try:
            ex = make_executor(ctx)
            if opts.record and opts.bag_dir is not None:
                rec = Recorder(opts.bag_dir, meta=meta, context=ctx)
                ex.add_node(rec)
            for s in specs:
                overrides = [Parameter(k, value=v) for k, v in s.params.items()]
                node = s.factory()(context=ctx, parameter_overrides=overrides)
                nodes[s.name] = node
                ex.add_node(node)
            plant = nodes["sim_plant"]
            if gc_ctl is not None:
                gc_ctl.start()
                sys.setswitchinterval(REALTIME_SWITCH_INTERVAL_S)
            last_progress = 0.0
            while True:
                if flag["stop"]:
                    reason = "interrupted"
                    break
                if plant.done:
                    reason = "exception" if plant.plant.exception else "duration"
                    break
                if wall_timeout_s and time.monotonic() - t_wall > wall_timeout_s:
                    reason = "timeout"
                    break
                ex.spin_once(timeout_sec=0.05)
                if gc_ctl is not None and not plant.loop_thread:
                    gc_ctl.idle()            # (a loop thread collects once each sample is answered)
                if progress is not None and time.monotonic() - last_progress > 0.1:
                    last_progress = time.monotonic()
                    progress(plant.plant.t)
        except Exception as e:  # noqa: BLE001 - a node crashed: still stop cleanly, close the bag
            reason, error = "crashed", f"{type(e).__name__}: {e}"
        finally:
            sys.setswitchinterval(switch_prev)
            if gc_ctl is not None:
                gc_ctl.stop()
            counters = _shutdown(ex, nodes, rec)
    rclpy.try_shutdown(context=ctx)
    restore_thread_priority(prio_prev)
    plant = nodes.get("sim_plant")
    return RunResult(reason, opts.bag_dir if rec is not None else None,
                     float(plant.plant.t) if plant is not None else 0.0,
                     time.monotonic() - t_wall, counters, error)


def _shutdown(ex, nodes: dict[str, Any], rec) -> dict[str, Any]:
    counters: dict[str, Any] = {}

    def hook(node) -> None:
        fn = getattr(node, "on_shutdown", None)
        if fn is not None:
            try:
                fn()
            except Exception as e:  # noqa: BLE001
                print(f"[{node.get_name()}] on_shutdown failed: {e}")

    def leave(name: str) -> None:
        node = nodes.get(name)
        if node is not None and ex is not None:
            try:
                ex.remove_node(node)
            except Exception:  # noqa: BLE001
                pass

    # 1. torque zero first: the NMPC and the supervisor leave, the supervisor's last word is zero
    leave("nmpc")
    leave("safety_supervisor")
    if "safety_supervisor" in nodes:
        hook(nodes["safety_supervisor"])
    if ex is not None:
        try:
            _spin_for(ex, DRAIN_S)
        except Exception:  # noqa: BLE001
            pass
    if "nmpc" in nodes:
        hook(nodes["nmpc"])
        counters["nmpc"] = {"updates": nodes["nmpc"].updates, "failures": nodes["nmpc"].failures,
                            "errors": nodes["nmpc"].errors}
    # 2. the rest report and stop, the recorder hears their last events
    for name in ("sim_plant", "estimator", "reference_server"):
        if name in nodes:
            hook(nodes[name])
    if "sim_plant" in nodes:
        counters["sim_plant"] = nodes["sim_plant"].counters()
        counters["sim_plant_timing"] = nodes["sim_plant"].timing_stats()
    if ex is not None:
        try:
            _spin_for(ex, DRAIN_S)
        except Exception:  # noqa: BLE001
            pass
    if rec is not None:
        rec.close()
        counters["recorder"] = dict(rec.counts)
    for node in [*nodes.values(), *([rec] if rec is not None else [])]:
        try:
            if ex is not None:
                ex.remove_node(node)
        except Exception:  # noqa: BLE001
            pass
        node.destroy_node()
    if ex is not None:
        ex.shutdown(timeout_sec=1.0)
    return counters
