"""Real-time graph benchmark: the whole simulated graph, ``--in-process`` and ``--processes``, at
400 and 500 Hz (the recorder running, as in every real run).

Per configuration, over the samples after the NMPC's first update (+ 0.1 s):
achieved rate (samples / wall span of their receipt), loop period mean +- SD (receive times of
/joint_states at the recorder), measurement-to-command latency p50 / p99 (receipt of the
answering /command minus receipt of the sample, both at the recorder), missed deadlines (the
answer arrived after the next sample, or never), plant timer overruns, and CPU per node
(/proc/<pid>/stat utime + stime over the run; in-process: the one process, getrusage).

Issue 6 targets (2-core machine): 500 Hz in-process with period SD <= 0.2 ms and latency
p99 <= 1 ms; 400 Hz with --processes (spec: 383-387 Hz, SD ~0.99 ms).

Usage: ``python benchmarks/graph_rate.py [--duration 6] [--robot pendubot] [--only in-process]``
"""

from __future__ import annotations

import argparse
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


def bench(in_process: bool, rate: float, duration: float, robot: str, root: Path) -> dict:
    name = f"{'inproc' if in_process else 'procs'}_{rate:g}"
    opts = SimOptions(robot=robot, lockstep=False, rate_hz=rate, in_process=in_process,
                      duration_s=duration, bag_dir=root / name / "bag")
    poller = CpuPoller()
    ru0 = resource.getrusage(resource.RUSAGE_SELF)
    w0 = time.monotonic()
    out = run_sim(opts, root / name, report=False, plot=False, quiet=True,
                  on_started=None if in_process else poller.start, wall_timeout_s=duration + 120)
    wall = time.monotonic() - w0
    ru1 = resource.getrusage(resource.RUSAGE_SELF)
    if in_process:
        used = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
        cpu = {"all nodes (1 process)": 100.0 * used / wall}
    else:
        cpu = poller.stop()
    m = metrics(out["bag"])
    m["cpu_percent"] = cpu
    m["reason"] = out["result"].reason
    return {"name": name, **m}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", type=float, default=6.0, help="simulated (= wall) seconds per run")
    p.add_argument("--robot", default="pendubot")
    p.add_argument("--only", choices=("in-process", "processes"), default=None)
    p.add_argument("--rates", type=float, nargs="+", default=[400.0, 500.0])
    a = p.parse_args()
    archs = [True, False] if a.only is None else [a.only == "in-process"]
    rows = []
    with tempfile.TemporaryDirectory(prefix="graph_rate_") as tmp:
        for in_process in archs:
            for rate in a.rates:
                r = bench(in_process, rate, a.duration, a.robot, Path(tmp))
                rows.append(r)
                print(f"{r['name']:<12} rate {r['rate_hz']:7.1f} Hz | period {r['period_mean_ms']:.3f} +- "
                      f"{r['period_sd_ms']:.3f} ms (max {r['period_max_ms']:.2f}) | latency p50 "
                      f"{r['lat_p50_ms']:.3f} / p99 {r['lat_p99_ms']:.3f} ms | missed {r['missed']}/"
                      f"{r['samples']} | overruns {r['overruns']} | solve {r['solve_mean_ms']:.3f} ms | "
                      f"failed {r['failed']} | {r['reason']}", flush=True)
                print("             CPU %: " + ", ".join(f"{k} {v:.0f}" for k, v in r["cpu_percent"].items()),
                      flush=True)


if __name__ == "__main__":
    main()
