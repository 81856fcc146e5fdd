"""Does a short EEVDF time slice help a 400-Hz loop beside CPU-bound processes? (decision 0061)

A loop thread wakes on the absolute 2.5-ms grid (``time.sleep``, timer slack 1 us), then burns
``--work`` s of CPU, as the composed answer path does.  Per slice (``set_sched_slice``; 0 = the
kernel's default) and work, with ``--burners`` CPU-bound processes (``while True: pass``)
beside it, it prints the wake-up lateness p99 and, for the end of the work beyond its own
length ("done"), p50 / p99 / p99.9 / max and the share over 1 ms (an answer that late is not
fresh at 400 Hz).  Runs are interleaved over ``--repeats`` rounds, so a noisy minute of the
machine falls on every setting.  No privilege is used.

``.venv/bin/python benchmarks/sched_slice.py --slices 0 1e-4 3e-4 6e-4 1e-3 --work 3e-4 6e-4``
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

import numpy as np

from dp_msgs_py.runtime import sched_slice_ns, set_sched_slice, set_timer_slack

PERIOD_S = 0.0025


def _child(slice_s: float, work_s: float, iterations: int) -> None:
    """One run (in its own process, so the slice starts from the kernel's default)."""
    got = set_sched_slice(slice_s) if slice_s > 0 else f"kernel slice {sched_slice_ns()} ns"
    set_timer_slack(1e-6)
    wake, done = np.empty(iterations), np.empty(iterations)
    t0 = time.monotonic() + 0.2
    for k in range(iterations):
        target = t0 + k * PERIOD_S
        d = target - time.monotonic()
        if d > 0:
            time.sleep(d)
        now = time.monotonic()
        wake[k] = now - target
        end = now + work_s
        while time.monotonic() < end:
            pass
        done[k] = time.monotonic() - target - work_s
    print(got, *(f"{v:.6e}" for v in np.concatenate([wake, done])))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--slices", type=float, nargs="+", default=[0.0, 1e-4, 3e-4, 6e-4, 1e-3],
                   help="scheduler slices, s (0: the kernel's default)")
    p.add_argument("--work", type=float, nargs="+", default=[3e-4, 6e-4], help="CPU per wake-up, s")
    p.add_argument("--burners", type=int, default=2)
    p.add_argument("--seconds", type=float, default=10.0, help="per run")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--child", nargs=2, type=float, help=argparse.SUPPRESS)
    a = p.parse_args()
    n = int(a.seconds / PERIOD_S)
    if a.child:
        _child(a.child[0], a.child[1], n)
        return 0
    runs: dict[tuple[float, float], list[np.ndarray]] = {}
    what: dict[tuple[float, float], str] = {}
    burn = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(a.burners)]
    try:
        for _ in range(a.repeats):
            for w in a.work:
                for s in a.slices:
                    out = subprocess.run([sys.executable, __file__, "--seconds", str(a.seconds),
                                          "--child", str(s), str(w)], capture_output=True,
                                         text=True, check=True).stdout.split()
                    k = out.index("ns") + 1
                    what[(s, w)] = " ".join(out[:k])
                    runs.setdefault((s, w), []).append(np.array(out[k:], dtype=float) * 1e3)
    finally:
        for b in burn:
            b.kill()
    print(f"{a.burners} burners, {a.repeats} x {a.seconds:g} s per setting; ms")
    print("work ms  slice                      | wake p99 | done p50 / p99 / p99.9 / max | done > 1 ms")
    for (s, w), rs in runs.items():
        v = np.concatenate(rs).reshape(-1, 2, n)            # runs x (wake, done) x iterations
        wake, done = v[:, 0].ravel(), v[:, 1].ravel()
        q = np.percentile(done, [50, 99, 99.9])
        print(f"{w * 1e3:7.2f}  {what[(s, w)]:<26} | {np.percentile(wake, 99):8.3f} | "
              f"{q[0]:.3f} / {q[1]:.3f} / {q[2]:.3f} / {done.max():.2f} | "
              f"{100 * np.mean(done > 1.0):.2f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
