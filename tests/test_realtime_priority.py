"""Real-time options: priority fallback, GC control, the plant's loop thread, bring-up plumbing.

Functional only (no timed assertions): SCHED_FIFO being refused is simulated by making
``os.sched_setscheduler`` raise PermissionError.
"""

from __future__ import annotations

import gc
import os
import sys
from pathlib import Path

import numpy as np
import pytest
from test_sim_node import IDEAL, Responder, graph, plant_node

from dp_bringup.graph import SimOptions, node_specs
from dp_msgs_py import runtime
from dp_msgs_py.runtime import GcControl, set_thread_priority


def _refuse(*args, **kw):
    raise PermissionError(1, "Operation not permitted")


@pytest.fixture
def no_rt(monkeypatch):
    """SCHED_FIFO and nice changes both refused (as for an unprivileged user)."""
    monkeypatch.setattr(os, "sched_setscheduler", _refuse)
    monkeypatch.setattr(os, "setpriority", _refuse)


@pytest.mark.unit
def test_priority_falls_back_to_nice(monkeypatch):
    monkeypatch.setattr(os, "sched_setscheduler", _refuse)
    calls = []
    monkeypatch.setattr(os, "setpriority", lambda *a: calls.append(a))
    what, prev = set_thread_priority(50, nice=-5)
    assert what.startswith("nice -5") and "not permitted" in what
    assert calls and calls[0][2] == -5 and prev is not None


@pytest.mark.unit
def test_priority_falls_back_to_normal(no_rt):
    what, prev = set_thread_priority(50)
    assert what.startswith("normal priority") and "not permitted" in what
    runtime.restore_thread_priority(prev)          # must not raise either


@pytest.mark.unit
def test_priority_zero_changes_nothing(no_rt):
    assert set_thread_priority(0) == ("normal priority", None)


@pytest.mark.unit
def test_realtime_priority_from_env(monkeypatch):
    for text, want in (("", 0), ("40", 40), ("x", 0), ("-3", 0)):
        monkeypatch.setenv("DP_REALTIME_PRIORITY", text)
        assert runtime.realtime_priority_from_env() == want


@pytest.mark.unit
def test_gc_control_restores_and_collects():
    was = gc.isenabled()
    gc.enable()
    try:
        outer, inner = GcControl(gen0=10), GcControl()
        outer.start()
        inner.start()
        assert not gc.isenabled()
        junk = [[i] for i in range(100)]
        for x in junk:
            x.append(x)                            # cycles: only a collection frees them
        del junk
        assert outer.idle()
        inner.stop()
        assert not gc.isenabled()                  # the outer one still holds it
        outer.stop()
        assert gc.isenabled()
    finally:
        gc.unfreeze()
        if not was:
            gc.disable()


@pytest.mark.ros
def test_plant_loop_thread_runs_when_priority_refused(ros, no_rt):
    plant = plant_node(ros, lockstep=False, realtime_priority=50, duration_s=0.1, **IDEAL)
    resp = Responder(ros)
    assert plant.loop_thread and plant.executor_priority == 50
    with graph(ros, plant, resp) as ex:
        assert runtime.spin_until(ex, lambda: plant.done, timeout_s=10.0)
        assert runtime.spin_until(ex, lambda: any(e["kind"] == "end" for e in resp.events), timeout_s=2.0)
    assert plant.priority.startswith("normal priority") and "not permitted" in plant.priority
    stamps = resp.sequence()[0]
    assert len(stamps) >= 10 and np.all(np.diff(stamps) % 2500000 == 0)   # on the period grid
    kinds = [e["kind"] for e in resp.events]
    assert "timing" in kinds and kinds.index("timing") < kinds.index("end")
    timing = next(e for e in resp.events if e["kind"] == "timing")
    assert timing["priority"] == plant.priority
    if timing["samples"]:
        assert {"rate_hz", "period_sd_ms", "latency_p99_ms", "late_answers"} <= set(timing)
    # the simulated time kept up with the slots, published or skipped
    assert plant.plant.k == plant.samples - 1 + plant.missed_periods


@pytest.mark.ros
def test_plant_timer_mode_still_available(ros):
    plant = plant_node(ros, lockstep=False, realtime_thread=False, **IDEAL)
    resp = Responder(ros)
    assert not plant.loop_thread
    with graph(ros, plant, resp) as ex:
        assert runtime.spin_until(ex, lambda: len(resp.samples) >= 5, timeout_s=5.0)
    assert plant.timing_stats() == {}


@pytest.mark.unit
def test_bringup_priority_plumbing():
    from dp_bringup.processes import child_priority_env

    rt = SimOptions(robot="pendubot", lockstep=False, realtime_priority=50, duration_s=1.0)
    ls = SimOptions(robot="pendubot", lockstep=True, realtime_priority=50, duration_s=1.0)
    assert node_specs(rt)[0].params["realtime_priority"] == 50
    assert node_specs(ls)[0].params["realtime_priority"] == 0
    env = {"A": "1", "DP_REALTIME_PRIORITY": "7"}
    assert child_priority_env(env, rt, "estimator")["DP_REALTIME_PRIORITY"] == "50"
    assert child_priority_env(env, rt, "recorder")["DP_REALTIME_PRIORITY"] == "40"
    assert "DP_REALTIME_PRIORITY" not in child_priority_env(env, ls, "estimator")
    assert child_priority_env(env, rt, "nmpc")["A"] == "1"


@pytest.mark.ros
def test_cli_realtime_priority(tmp_path):
    import argparse

    from dp_bringup import cli

    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="cmd")
    cli._sim_parser(sub)
    a = p.parse_args(["sim", "--robot", "pendubot", "--realtime", "--run-dir", str(tmp_path / "r")])
    assert cli.options_from_args(a)[0].realtime_priority == 50
    a = p.parse_args(["sim", "--robot", "pendubot", "--realtime", "--realtime-priority", "0",
                      "--run-dir", str(tmp_path / "r")])
    assert cli.options_from_args(a)[0].realtime_priority == 0


@pytest.mark.unit
def test_cpu_steal_reads_the_aggregate_line_of_proc_stat(tmp_path):
    stat = tmp_path / "stat"
    #                user nice system idle iowait irq softirq steal guest guest_nice
    stat.write_text("cpu  100 0 20 800 5 0 5 70 0 0\ncpu0 50 0 10 400 2 0 2 35 0 0\n")
    steal = runtime.CpuSteal(str(stat))
    with steal:
        stat.write_text("cpu  160 0 30 880 5 0 5 120 0 0\n")     # +60 +10 +80 idle +50 steal
    assert steal.fraction == pytest.approx(50 / 200)
    assert steal.describe() == "host steal 25.0 % of CPU time"


@pytest.mark.unit
def test_cpu_steal_is_unknown_without_proc_stat(tmp_path):
    with runtime.CpuSteal(str(tmp_path / "absent")) as steal:
        pass
    assert steal.fraction is None and steal.describe() == "host steal unknown"
    (tmp_path / "garbled").write_text("intr 1 2 3\n")
    with runtime.CpuSteal(str(tmp_path / "garbled")) as steal:
        pass
    assert steal.fraction is None


@pytest.mark.unit
def test_a_failed_real_time_check_is_skipped_only_when_the_host_stole_the_cpu(tmp_path):
    from conftest import unless_host_stole

    stat = tmp_path / "stat"
    stat.write_text("cpu  100 0 0 100 0 0 0 0\n")
    with runtime.CpuSteal(str(stat)) as steal:
        stat.write_text("cpu  190 0 0 200 0 0 0 10\n")              # 5 % stolen: at the limit
    with pytest.raises(AssertionError), unless_host_stole(steal, limit=0.05):
        raise AssertionError("late")
    stat.write_text("cpu  100 0 0 100 0 0 0 0\n")
    with runtime.CpuSteal(str(stat)) as steal:
        stat.write_text("cpu  150 0 0 120 0 0 0 30\n")              # 30 % stolen
    with pytest.raises(pytest.skip.Exception, match="not a real-time run: host steal 30.0 %"), \
            unless_host_stole(steal, limit=0.05):
        raise AssertionError("late")
    with unless_host_stole(steal, limit=0.05):                        # nothing failed: passes
        pass


def _policy_and_nice() -> tuple[int, int]:
    import threading

    return os.sched_getscheduler(0), os.getpriority(os.PRIO_PROCESS, threading.get_native_id())


@pytest.mark.unit
def test_identification_workers_drop_the_real_time_priority_they_inherit():
    """A worker process or thread started from a SCHED_FIFO loop thread runs its fit at normal
    priority (at SCHED_FIFO it would starve the loop on its core; decision 0025)."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from dp_nmpc.commissioning import identification_pool, normal_priority

    out: dict[str, tuple[int, int]] = {}

    def from_a_fifo_thread() -> None:
        what, prev = set_thread_priority(10)
        if not what.startswith("SCHED_FIFO"):
            out["skip"] = (0, 0)
            return
        try:
            pool = identification_pool()
            out["process"] = pool.submit(_policy_and_nice).result(timeout=120)
            pool.shutdown()
            with ThreadPoolExecutor(1, initializer=normal_priority) as tp:
                out["thread"] = tp.submit(_policy_and_nice).result()
            out["self"] = _policy_and_nice()
        finally:
            runtime.restore_thread_priority(prev)

    t = threading.Thread(target=from_a_fifo_thread)
    t.start()
    t.join()
    if "skip" in out:
        pytest.skip("SCHED_FIFO not permitted here: nothing is inherited")
    assert out["self"][0] == os.SCHED_FIFO
    assert out["process"][0] == os.SCHED_OTHER and out["process"][1] >= 0
    assert out["thread"][0] == os.SCHED_OTHER and out["thread"][1] >= 0


def _as_nobody(code: str) -> str:
    """stdout of ``python -c code`` as uid nobody with no capabilities (skips where that
    cannot be done); fails on a non-zero exit."""
    import shutil
    import stat
    import subprocess

    import dp_msgs_py

    setpriv = shutil.which("setpriv")
    if os.geteuid() != 0 or setpriv is None:
        pytest.skip("the unprivileged check needs root and setpriv to drop to uid nobody")
    for d in (*Path(dp_msgs_py.__file__).resolve().parents, *Path(sys.prefix).resolve().parents):
        if not os.stat(d).st_mode & stat.S_IXOTH:   # e.g. a clone under a mktemp -d folder
            pytest.skip(f"uid nobody cannot reach the project through {d} (mode "
                        f"{stat.S_IMODE(os.stat(d).st_mode):o}); the unprivileged check needs it")
    out = subprocess.run([setpriv, "--reuid=65534", "--regid=65534", "--clear-groups",
                          "--inh-caps=-all", "--bounding-set=-all", sys.executable, "-c", code],
                         capture_output=True, text=True, timeout=60,
                         env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert out.returncode == 0, out.stderr
    return out.stdout


@pytest.mark.unit
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl timer slack is Linux's")
def test_timer_slack_is_per_thread_and_needs_no_privilege():
    """``set_timer_slack`` sets the calling thread's slack only (read back with prctl), and an
    unprivileged user (uid nobody, no capabilities) may do it: it is not a privilege."""
    import threading

    from dp_msgs_py.runtime import set_timer_slack, timer_slack_ns

    before = timer_slack_ns()
    seen: dict[str, object] = {}

    def worker() -> None:
        seen["what"] = set_timer_slack(2e-6)
        seen["slack"] = timer_slack_ns()

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert seen == {"what": "timer slack 2000 ns", "slack": 2000}
    assert timer_slack_ns() == before                  # this thread's own slack is untouched
    assert set_timer_slack(0.0) == "timer slack unchanged"
    out = _as_nobody("from dp_msgs_py.runtime import set_timer_slack, timer_slack_ns; import os; "
                     "print(os.geteuid(), set_timer_slack(1e-6), timer_slack_ns())")
    assert out.split() == ["65534", "timer", "slack", "1000", "ns", "1000"], out



@pytest.mark.unit
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="sched_setattr is Linux's")
def test_sched_slice_is_per_thread_keeps_nice_and_needs_no_privilege():
    """``set_sched_slice`` sets the calling thread's EEVDF slice only (read back with
    sched_getattr), keeps its nice value, leaves a SCHED_FIFO thread alone, and an unprivileged
    user (uid nobody, no capabilities) may do it: it is not a privilege."""
    import threading

    from dp_msgs_py.runtime import sched_slice_ns, set_sched_slice

    before = sched_slice_ns()
    if not before:
        pytest.skip(f"this kernel reports no fair-task slice (sched_getattr gives {before!r}; "
                    "custom slices came with Linux 6.12)")
    seen: dict[str, object] = {}

    def worker() -> None:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, 5)      # raising nice needs no privilege
        seen["what"] = set_sched_slice(2e-4)
        seen["slice"] = sched_slice_ns()
        seen["nice"] = os.getpriority(os.PRIO_PROCESS, tid)
        seen["clamped"] = set_sched_slice(1e-6)     # the kernel's floor: 0.1 ms

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert seen == {"what": "scheduler slice 200000 ns", "slice": 200000, "nice": 5,
                    "clamped": "scheduler slice 100000 ns"}
    assert sched_slice_ns() == before                  # this thread's own slice is untouched
    assert set_sched_slice(0.0) == "scheduler slice unchanged"

    def fifo() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        except OSError:
            seen["fifo"] = "not permitted"
            return
        seen["fifo"] = set_sched_slice(2e-4)
        seen["policy"] = os.sched_getscheduler(0)

    t = threading.Thread(target=fifo)
    t.start()
    t.join()
    if seen["fifo"] != "not permitted":
        assert seen["fifo"] == "scheduler slice unchanged (not SCHED_OTHER)"
        assert seen["policy"] == os.SCHED_FIFO
    out = _as_nobody("from dp_msgs_py.runtime import set_sched_slice, sched_slice_ns; import os; "
                     "print(os.geteuid(), set_sched_slice(3e-4), sched_slice_ns())")
    assert out.split() == ["65534", "scheduler", "slice", "300000", "ns", "300000"], out
