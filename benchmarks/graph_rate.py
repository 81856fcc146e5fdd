"""Real-time graph benchmark: the whole simulated graph, ``--in-process`` and ``--processes``, at
400 and 500 Hz (the recorder running, as in every real run).

Per configuration, over the samples after the NMPC's first update (+ 0.1 s):
achieved rate (samples / wall span of their receipt), loop period mean +- SD (receive times of
/joint_states at the recorder), measurement-to-command latency p50 / p99 (receipt of the
answering /command minus receipt of the sample, both at the recorder), missed deadlines (the
answer arrived after the next sample, or never), plant timer overruns, and CPU per node
(/proc/<pid>/stat utime + stime over the run; in-process: the one process, getrusage).

Plant side (the sim plant's loop thread, its ``timing`` event in the bag): achieved rate and
period of its publish times, latency = sample published -> answering /command received by the
plant, late answers (not there when the next slot started), start lateness vs the absolute
schedule.  This is the control loop as the plant sees it; the recorder-side numbers add the
recorder's own scheduling (in-process: its place in the executor queue).

Machine load over each run: /proc/stat busy time of all cores, ours (the benchmark process and
its children) and the rest ("others": e.g. other simulations sharing the machine), and the
1-min load average at the start and the end.  In-process, CPU per thread (main = executor,
the plant loop, DDS threads) from /proc/self/task.

Real-time priority (``--realtime-priority N``, default 50; 0 = normal): SCHED_FIFO for the plant
loop and every executor of the control path (see ``dp_bringup.inprocess`` / ``processes``).

Issue 6 targets (2-core machine): 500 Hz in-process with period SD <= 0.2 ms and latency
p99 <= 1 ms; 400 Hz with --processes (spec: 383-387 Hz, SD ~0.99 ms).

Usage: ``python benchmarks/graph_rate.py [--duration 20] [--repeat 2] [--robot pendubot]
[--only in-process|processes] [--rates 400 500] [--realtime-priority 50] [--json FILE]``
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from dp_bringup.bagdata import read_run
from dp_bringup.cli import run_sim
from dp_bringup.graph import SimOptions

TICK = os.sysconf("SC_CLK_TCK")


def proc_cpu_s(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / TICK      # utime, stime (fields 14, 15)


def machine_busy_s() -> tuple[float, float]:
    """(busy CPU seconds of all cores, wall-ish total CPU seconds) from /proc/stat."""
    v = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle = v[3] + v[4]                       # idle + iowait
    total = sum(v[:8])                       # user .. steal
    return (total - idle) / TICK, total / TICK


def loadavg1() -> float:
    return float(Path("/proc/loadavg").read_text().split()[0])


class ThreadPoller:
    """In-process: CPU per thread of this process (/proc/self/task), first and last readings."""

    def __init__(self) -> None:
        self.first: dict[int, tuple[float, float, str]] = {}
        self.last: dict[int, tuple[float, float, str]] = {}
        self._stop = threading.Event()
        self._me = 0
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        self._me = threading.get_native_id()
        while not self._stop.is_set():
            now = time.monotonic()
            try:
                tids = [int(t) for t in os.listdir("/proc/self/task")]
            except OSError:
                tids = []
            for tid in tids:
                if tid == self._me:
                    continue
                try:
                    raw = Path(f"/proc/self/task/{tid}/stat").read_text()
                except OSError:
                    continue
                comm = raw[raw.index("(") + 1:raw.rindex(")")]
                f = raw.rsplit(")", 1)[1].split()
                c = (int(f[11]) + int(f[12])) / TICK
                self.first.setdefault(tid, (now, c, comm))
                self.last[tid] = (now, c, comm)
            self._stop.wait(0.2)

    def stop(self, wall: float) -> dict[str, float]:
        self._stop.set()
        self._thread.join()
        pid = os.getpid()
        out: dict[str, float] = {}
        for tid, (_, c1, comm) in self.last.items():
            c0 = self.first[tid][1]
            if tid == pid:
                key = "executor (main thread)"
            elif comm.startswith("python"):
                key = "plant loop + other Python threads"
            else:
                key = "DDS/rclpy threads"
            out[key] = out.get(key, 0.0) + 100.0 * (c1 - c0) / wall
        return out


class CpuPoller:
    """Polls /proc/<pid>/stat of the children every 0.2 s; keeps first and last readings."""

    def __init__(self) -> None:
        self.pids: dict[str, int] = {}
        self.first: dict[str, tuple[float, float]] = {}
        self.last: dict[str, tuple[float, float]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self, children) -> None:
        self.pids = {n: c.pid for n, c in children.items()}
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic()
            for n, pid in self.pids.items():
                c = proc_cpu_s(pid)
                if c is not None:
                    self.first.setdefault(n, (now, c))
                    self.last[n] = (now, c)
            self._stop.wait(0.2)

    def stop(self) -> dict[str, float]:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()
        out = {}
        for n in self.last:
            (t0, c0), (t1, c1) = self.first[n], self.last[n]
            out[n] = 100.0 * (c1 - c0) / (t1 - t0) if t1 > t0 else float("nan")
        return out


def metrics(bag: Path) -> dict[str, float]:
    run = read_run(bag)
    js, cmd, diag = run.joint_states, run.command, run.diagnostics
    start = float(diag["state_stamp_s"][0]) + 0.1 if len(diag.get("state_stamp_s", [])) else js.t[0]
    keep = js.t >= start
    t, log = js.t[keep], js.log[keep]
    per = np.diff(log)
    first: dict[int, float] = {}
    for ns, lg in sorted(zip(np.round(cmd.t * 1e9).astype(np.int64).tolist(), cmd.log.tolist(),
                             strict=True), key=lambda x: x[1]):
        first.setdefault(ns, lg)
    ns_js = np.round(t * 1e9).astype(np.int64)
    lat, missed = [], 0
    for k in range(len(t) - 1):
        ans = first.get(int(ns_js[k]))
        if ans is None or ans > log[k + 1]:
            missed += 1
        if ans is not None:
            lat.append(ans - log[k])
    lat = np.array(lat)
    overruns = max([int(e.get("overruns", 0)) for e in run.events if e.get("kind") in ("end", "shutdown")]
                   or [0])
    return {"samples": int(len(t)), "rate_hz": (len(t) - 1) / (log[-1] - log[0]),
            "period_mean_ms": per.mean() * 1e3, "period_sd_ms": per.std() * 1e3,
            "period_max_ms": per.max() * 1e3,
            "lat_p50_ms": np.percentile(lat, 50) * 1e3, "lat_p99_ms": np.percentile(lat, 99) * 1e3,
            "missed": missed, "overruns": overruns,
            "solve_mean_ms": float(np.nanmean(diag["solve_time_s"])) * 1e3,
            "failed": int(np.sum(diag["status"] != 0))}


def plant_timing(bag: Path) -> dict:
    """The plant's own ``timing`` event (empty if the plant ran without its loop thread)."""
    ev = [e for e in read_run(bag).events if e.get("kind") == "timing"]
    return ev[-1] if ev else {}


def bench(in_process: bool, rate: float, duration: float, robot: str, root: Path,
          priority: int, rep: int = 1) -> dict:
    name = f"{'inproc' if in_process else 'procs'}_{rate:g}"
    opts = SimOptions(robot=robot, lockstep=False, rate_hz=rate, in_process=in_process,
                      duration_s=duration, bag_dir=root / f"{name}_{rep}" / "bag",
                      realtime_priority=priority)
    poller = CpuPoller()
    tpoller = ThreadPoller() if in_process else None
    ru0 = resource.getrusage(resource.RUSAGE_SELF)
    ruc0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    b0, l0 = machine_busy_s(), loadavg1()
    w0 = time.monotonic()
    if tpoller is not None:
        tpoller.start()
    out = run_sim(opts, root / f"{name}_{rep}", report=False, plot=False, quiet=True,
                  on_started=None if in_process else poller.start, wall_timeout_s=duration + 120)
    wall = time.monotonic() - w0
    b1, l1 = machine_busy_s(), loadavg1()
    ru1 = resource.getrusage(resource.RUSAGE_SELF)
    ruc1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    own = ((ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
           + (ruc1.ru_utime - ruc0.ru_utime) + (ruc1.ru_stime - ruc0.ru_stime))
    if in_process:
        cpu = {"all nodes (1 process)": 100.0 * own / wall, **tpoller.stop(wall)}
    else:
        cpu = poller.stop()
    m = metrics(out["bag"])
    m["cpu_percent"] = cpu
    m["reason"] = out["result"].reason
    busy = b1[0] - b0[0]
    m["load"] = {"machine_busy_pct": 100.0 * busy / wall, "ours_pct": 100.0 * own / wall,
                 "others_pct": 100.0 * (busy - own) / wall, "loadavg1_start": l0, "loadavg1_end": l1,
                 "cores": os.cpu_count()}
    m["plant"] = plant_timing(out["bag"])
    m["priority"] = m["plant"].get("priority", "?")
    return {"name": name, "rep": rep, **m}


def print_row(r: dict) -> None:
    print(f"{r['name']:<11}#{r['rep']} recorder: rate {r['rate_hz']:6.1f} Hz | period "
          f"{r['period_mean_ms']:.3f} +- {r['period_sd_ms']:.3f} ms (max {r['period_max_ms']:.2f}) | "
          f"latency p50 {r['lat_p50_ms']:.3f} / p99 {r['lat_p99_ms']:.3f} ms | missed "
          f"{r['missed']}/{r['samples']} | solve "
          f"{r['solve_mean_ms']:.3f} ms | failed {r['failed']} | {r['reason']}", flush=True)
    pt = r["plant"]
    if pt.get("samples"):
        print(f"{'':<13}plant:    rate {pt['rate_hz']:6.1f} Hz | period {pt['period_mean_ms']:.3f} +- "
              f"{pt['period_sd_ms']:.3f} ms (max {pt['period_max_ms']:.2f}) | latency p50 "
              f"{pt['latency_p50_ms']:.3f} / p99 {pt['latency_p99_ms']:.3f} ms "
              f"(max {pt['latency_max_ms']:.2f})"
              f" | late answers {pt['late_answers']}/{pt['samples']} (unanswered {pt['unanswered']}) | "
              f"start late p99 {pt['start_late_p99_ms']:.3f} ms | overruns {pt['overruns']} "
              f"(slots {pt['missed_periods']})", flush=True)
    print(f"{'':<13}priority: {r['priority']}", flush=True)
    print(f"{'':<13}CPU %: " + ", ".join(f"{k} {v:.0f}" for k, v in r["cpu_percent"].items()), flush=True)
    ld = r["load"]
    print(f"{'':<13}load: machine {ld['machine_busy_pct']:.0f} % of {ld['cores'] * 100} % (ours "
          f"{ld['ours_pct']:.0f}, others {ld['others_pct']:.0f}); loadavg1 {ld['loadavg1_start']:.2f} -> "
          f"{ld['loadavg1_end']:.2f}", flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", type=float, default=20.0, help="simulated (= wall) seconds per run")
    p.add_argument("--repeat", type=int, default=1, help="runs per configuration")
    p.add_argument("--robot", default="pendubot")
    p.add_argument("--only", choices=("in-process", "processes"), default=None)
    p.add_argument("--rates", type=float, nargs="+", default=[400.0, 500.0])
    p.add_argument("--realtime-priority", type=int, default=50, metavar="N",
                   help="SCHED_FIFO priority of the control path (falls back to nice, then "
                        "normal); 0 = normal")
    p.add_argument("--json", default="", help="write every row to this JSON file")
    a = p.parse_args()
    archs = [True, False] if a.only is None else [a.only == "in-process"]
    rows = []
    with tempfile.TemporaryDirectory(prefix="graph_rate_") as tmp:
        for rep in range(1, a.repeat + 1):
            for in_process in archs:
                for rate in a.rates:
                    r = bench(in_process, rate, a.duration, a.robot, Path(tmp), a.realtime_priority, rep)
                    rows.append(r)
                    print_row(r)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1, default=str))


if __name__ == "__main__":
    main()
