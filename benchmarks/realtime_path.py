"""The real-time answer path without privilege: ``dp-bringup hardware --fake-client`` dry runs.

Issue 20's protocol.  Each run is what a user starts (``dp-bringup hardware --robot R
--fake-client --duration D --rate HZ --realtime-priority P``, recorder included), with the
layout ``--composed`` (the bridge's loop thread answers each sample: estimate -> feedback ->
supervise -> send, then prepare) or ``--separate-processes`` (one process per node), the fake
client answering at once (``instant``) or replaying the request durations of a real cell-202
control run (``cell202``: latency and stalls of the platform), with 0 or more CPU-bound
processes (``while True: pass``) beside it.  Priority 0 means nothing raised: no SCHED_FIFO and
no nice change for any process (the machine may run as root: this is dropped explicitly).

Per configuration, from the bridge's own account (``BridgeLoop.timing_summary``, in its last
``/safety/status`` in the bag): sample -> command latency (the sample's stamp to the moment the
answering command reached the bridge's loop) p50 / p99 / p99.9 (medians over the runs, and the
worst run) and max; the share of iterations without a fresh command (fresh = within
``answer_wait_periods`` = 0.6 periods; pooled over the runs; and of those the ones whose own
platform requests after the stamp, half of get_position + get_velocity + get_torque, took less
than that: the misses the platform's stalls left time for); the SD of the sample period
(median); and the first swing-up's success over the runs: the measured positions inside the
organisers' upright box (wrapped |q1 - pi|, |q2| < 0.2 rad) for ``--hold`` s without a break,
entered before the controller's first brake after its first swing-up began (recovery; a
brake to rest before it, at the startup's hand-over, does not count), no abort.

Defaults are the full protocol (400 and 500 Hz x 0 and 2 burners x composed and separate x
instant and replayed x pendubot and acrobot, 40 runs each, priority 0: 640 runs of about 25 s
each, 4-5 hours): run it on a quiet machine.  A quick check:
``.venv/bin/python benchmarks/realtime_path.py --runs 2 --duration 10 --robots pendubot
--rates 400 --burners 0 --call-times instant``.  ``--realtime-priority 0 50`` adds runs with
the privilege (SCHED_FIFO 50 where permitted).  ``--json FILE`` writes every run's figures;
``--keep DIR`` keeps each run's folder (bag, report) to look into a failed run;
``--hardware-args ...`` (last) passes the rest to every ``dp-bringup hardware``, e.g.
``--no-startup`` to tell the startup identification's part in a result (decision 0044);
``--fake-client-json '{"period_s": 0.0005}'`` gives the fake cell a finer internal cycle
(default: its 2.5-ms plant period).
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from dp_bringup.bagdata import read_run
from dp_bringup.benchmark import upright_mask
from dp_hardware_bridge.cloudpendulum import WORST_ANSWERS

BIN = Path(sys.executable).parent
MODE_BRAKE = 2.0                 # /nmpc/diagnostics ``mode`` code of the recovery's brake
MODE_SWING_UP = 0.0              # ... and of the swing-up


@contextlib.contextmanager
def burners(n: int) -> Iterator[list[int]]:
    """``n`` CPU-bound processes for the duration of the block (stopped by their pids)."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        yield [p.pid for p in procs]
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait()


def first_swing_up_ok(run_dir: Path, hold_s: float) -> tuple[bool, float | None]:
    """(success, first upright s after the controller started) of the run's first swing-up."""
    data = read_run(run_dir / "bag")
    js, diag = data.joint_states, data.diagnostics
    if not len(js.t) or "state_stamp_s" not in diag or not len(diag["state_stamp_s"]):
        return False, None
    t0 = float(diag["state_stamp_s"][0])
    mode = np.asarray(diag["mode"])
    # the first swing-up may follow a brake to rest (the startup's hand-over while it swings)
    swinging = mode == MODE_SWING_UP
    after = np.cumsum(swinging) > 0
    brake = (mode == MODE_BRAKE) & after
    t_brake = float(diag["state_stamp_s"][np.argmax(brake)]) if brake.any() else math.inf
    up = upright_mask(js.position)
    t = js.t
    start = None
    first = None
    for k in range(len(t)):
        if up[k] and start is None:
            start = t[k]
            first = first if first is not None else float(start - t0)
        if start is not None and (not up[k] or k == len(t) - 1):
            if start < t_brake and t[k] - start >= hold_s:
                return True, first
            start = None
    return False, first


def bridge_timing(run_dir: Path) -> dict[str, Any] | None:
    data = read_run(run_dir / "bag")
    final = [s for s in data.safety if s.get("source") == "cloudpendulum_bridge" and "timing" in s]
    return final[-1]["timing"] if final else None


def one_run(cfg: dict[str, Any], args: argparse.Namespace, k: int) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="rtpath_") as tmp:
        run_dir = (Path(args.keep) / f"{cfg['robot']}_{cfg['rate']:.0f}_{cfg['burners']}_{cfg['priority']}_"
                   f"{cfg['layout']}_{cfg['call_times']}_{k}") if args.keep else Path(tmp) / "run"
        domain = 101 + (os.getpid() + k) % 120
        env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
        env.pop("DP_FAKE_CLIENT", None)
        if args.fake_client_json:          # the fake cell's own options (SimPlantConfig fields)
            env["DP_FAKE_CLIENT"] = args.fake_client_json
        env.pop("CLOUDPENDULUM_TOKEN", None)        # a dry run needs no token
        argv = [str(BIN / "dp-bringup"), "hardware", "--robot", cfg["robot"], "--fake-client",
                "--duration", str(args.duration), "--rate", str(cfg["rate"]),
                "--realtime-priority", str(cfg["priority"]),
                "--composed" if cfg["layout"] == "composed" else "--separate-processes",
                "--fake-call-times", cfg["call_times"], "--run-dir", str(run_dir),
                "--domain-id", str(domain), "--no-plot", *args.hardware_args]
        t0 = time.monotonic()
        proc = subprocess.run(argv, env=env, capture_output=True, text=True,
                              timeout=args.duration + 180)
        out: dict[str, Any] = {**cfg, "run": k, "returncode": proc.returncode,
                               "wall_s": time.monotonic() - t0}
        if not (run_dir / "report.json").is_file():
            out["error"] = (proc.stdout + proc.stderr)[-800:]
            return out
        rep = json.loads((run_dir / "report.json").read_text())
        out["aborted"] = bool(rep.get("aborted"))
        out["timing"] = bridge_timing(run_dir)
        ok, first = first_swing_up_ok(run_dir, args.hold)
        out["swing_up_ok"] = ok and not out["aborted"]
        out["first_upright_s"] = first
        return out


#: width of the time bins of ``worst_answer_times``, s
WORST_BIN_S = 0.05


def _fmt(v: float | None, spec: str = "{:.2f}") -> str:
    return "stale" if v is None else spec.format(v)


def summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    tim = [r["timing"] for r in runs if r.get("timing")]
    s: dict[str, Any] = {"runs": len(runs), "with_timing": len(tim),
                         "swing_ups_ok": sum(bool(r.get("swing_up_ok")) for r in runs)}
    if not tim:
        return s

    def col(name: str) -> list[float | None]:
        return [t.get(name) for t in tim]

    for name in ("latency_p50_ms", "latency_p99_ms", "latency_p99_9_ms"):
        vals = col(name)
        finite = [v for v in vals if v is not None]
        # None: that run left more than (100 - p) % unanswered in time; it is the worst
        s[name + "_median"] = float(np.median(finite)) if len(finite) * 2 > len(vals) else None
        s[name + "_worst"] = None if len(finite) < len(vals) else float(max(finite))
    mx = [v for v in col("latency_max_ms") if v is not None]
    s["latency_max_ms"] = float(max(mx)) if mx else None
    n = sum(int(t["iterations"]) for t in tim)
    stale = sum(int(t["not_fresh"]) for t in tim)
    s["iterations"], s["not_fresh"] = n, stale
    s["not_fresh_with_time"] = sum(int(t.get("not_fresh_with_time", 0)) for t in tim)
    s["platform_left_no_time"] = sum(int(t.get("platform_left_no_time", 0)) for t in tim)
    s["not_fresh_pct"] = 100.0 * stale / n if n else math.nan
    sd = [v for v in col("period_sd_ms") if v is not None]
    s["period_sd_ms_median"] = float(np.median(sd)) if sd else None
    s["worst_answer_times"] = worst_answer_times(tim)
    return s


def worst_answer_times(timings: list[dict[str, Any]], bin_s: float = WORST_BIN_S,
                       top: int = 4) -> list[tuple[float, int]]:
    """Where the runs' worst answers fall: (bin centre, s since the first sample; runs with one of
    their ``latency_worst`` in that bin), the ``top`` bins with most runs, in time order. A bin
    most runs share is the control path's own doing at that moment of the run, not the scheduler."""
    runs_in: dict[int, int] = {}
    for t in timings:
        for b in {round(w[0] / bin_s) for w in t.get("latency_worst") or []}:
            runs_in[b] = runs_in.get(b, 0) + 1
    best = sorted(runs_in.items(), key=lambda kv: (-kv[1], kv[0]))[:top]
    return [(round(b * bin_s, 3), n) for b, n in sorted(best)]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--robots", nargs="+", default=["pendubot", "acrobot"])
    p.add_argument("--rates", nargs="+", type=float, default=[400.0, 500.0])
    p.add_argument("--burners", nargs="+", type=int, default=[0, 2])
    p.add_argument("--layouts", nargs="+", default=["composed", "separate"],
                   choices=["composed", "separate"])
    p.add_argument("--call-times", nargs="+", default=["instant", "cell202"])
    p.add_argument("--realtime-priority", nargs="+", type=int, default=[0])
    p.add_argument("--runs", type=int, default=40, help="runs per configuration")
    p.add_argument("--duration", type=float, default=10.0, help="booking per run, s")
    p.add_argument("--hold", type=float, default=2.0, help="upright this long = a swing-up, s")
    p.add_argument("--json", default="", help="write every run's figures here")
    p.add_argument("--keep", default="", help="keep each run's folder (bag, report) under this folder")
    p.add_argument("--fake-client-json", default="",
                   help='the fake cell\'s options, e.g. \'{"period_s": 0.0005}\' (its internal cycle)')
    p.add_argument("--hardware-args", nargs=argparse.REMAINDER, default=[],
                   help="the rest of the line is passed to dp-bringup hardware (e.g. --no-startup)")
    a = p.parse_args(argv)
    # SIGTERM (or SIGINT, which a background job ignores) ends the burners and the run in progress
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    rows: list[tuple[dict[str, Any], dict[str, Any]]] = []
    every: list[dict[str, Any]] = []
    print("robot     Hz  burn prio layout    calls    | lat p50 / p99 (med, worst) / p99.9 (med, worst) / "
          "max ms | not fresh (of them: the platform left time) | period SD | first swing-up", flush=True)
    for robot, rate, nb, prio, layout, calls in itertools.product(
            a.robots, a.rates, a.burners, a.realtime_priority, a.layouts, a.call_times):
        cfg = {"robot": robot, "rate": rate, "burners": nb, "priority": prio, "layout": layout,
               "call_times": calls}
        runs = []
        with burners(nb):
            for k in range(a.runs):
                runs.append(one_run(cfg, a, k))
        every += runs
        s = summarise(runs)
        rows.append((cfg, s))
        errs = [r["error"] for r in runs if "error" in r]
        print(f"{robot:<9} {rate:>4.0f} {nb:>4} {prio:>4} {layout:<9} {calls:<8} | "
              f"{_fmt(s.get('latency_p50_ms_median'))} / {_fmt(s.get('latency_p99_ms_median'))}, "
              f"{_fmt(s.get('latency_p99_ms_worst'))} / {_fmt(s.get('latency_p99_9_ms_median'))}, "
              f"{_fmt(s.get('latency_p99_9_ms_worst'))} / {_fmt(s.get('latency_max_ms'), '{:.1f}')} | "
              f"{s.get('not_fresh', '-')} of {s.get('iterations', '-')} "
              f"({_fmt(s.get('not_fresh_pct'), '{:.3f}')} %; "
              f"with time {s.get('not_fresh_with_time', '-')}) | "
              f"{_fmt(s.get('period_sd_ms_median'), '{:.3f}')} | "
              f"{s['swing_ups_ok']} of {s['runs']}" + (f"  [{len(errs)} runs failed: {errs[0][-300:]}]"
                                                     if errs else ""), flush=True)
        if s.get("worst_answer_times"):
            print(f"  the runs' {WORST_ANSWERS} worst answers by time (s since the first sample, "
                  f"+-{WORST_BIN_S / 2 * 1e3:.0f} ms): "
                  + ", ".join(f"{b:.2f} s in {n} runs" for b, n in s["worst_answer_times"]),
                  flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps({"runs": every, "summary": [
            {**c, **s} for c, s in rows]}, indent=1, default=str))
    print("latency: the sample's stamp to the answering command at the bridge ('stale': that "
          "percentile was not answered within the fresh limit); medians over runs, the worst run; "
          "not fresh: no answer within answer_wait_periods (0.6 periods), pooled over runs; with time: "
          "of those, the samples whose own platform requests after the stamp took less than that")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
