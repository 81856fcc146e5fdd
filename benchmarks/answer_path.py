"""CPU of the composed answer path per sample: what the bridge's loop thread computes between a
sample's reading and its command, and after the send (issue 20, decision 0042).

The chain ``dp-bringup hardware`` builds (``dp_bringup.composed_node.build_chain``: the default
estimator, the product's controller with recovery and the startup identification, the
supervisor) in closed loop with a ``SimPlant`` of default realism, one sample per 2.5-ms period.
By default the loop sleeps out each period as the bridge does, so caches are as cold as on the
real path (``--no-pace``: back to back, warm caches).  The plant and the chain share a virtual
clock, so the run is the same whatever the machine's load; only the times differ.

Prints per robot, in ms, p50 / p90 / p99 / p99.9 / max of the answer (``ControlChain.answer``:
estimate, mode checks, feedback, supervise) and of its parts, and of the preparation after the
send (``ControlChain.after_send``), GC frozen as in the node.  Run it on a quiet machine.

    .venv/bin/python benchmarks/answer_path.py [--robots pendubot acrobot] [--duration 10]
"""

from __future__ import annotations

import argparse
import gc
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import numpy as np

from dp_bringup.composed_node import ComposedConfig, build_chain
from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
from dp_model import wrap_angle

PERIOD_S = 0.0025


def _timed(times: list[float], fn: Callable[..., Any]) -> Callable[..., Any]:
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            times.append(time.perf_counter() - t0)
    return wrapper


def run(robot: str, duration_s: float, pace: bool) -> dict[str, np.ndarray]:
    """Per-sample durations (s) of the answer, its parts and the preparation, and the plant's
    final true state (4,) (a sanity line: the run swung up)."""
    clock = {"t": 0.0}
    chain, _ = build_chain(ComposedConfig(robot=robot), PERIOD_S, wall_s=lambda: clock["t"])
    times: dict[str, list[float]] = defaultdict(list)
    est, sup, ctrl = chain.estimator, chain.supervisor, chain.controller
    est.update = _timed(times["estimator"], est.update)
    sup.on_state = _timed(times["supervisor"], sup.on_state)
    sup.on_command = _timed(times["supervisor"], sup.on_command)
    ctrl.feedback = _timed(times["feedback"], ctrl.feedback)
    plant = SimPlant(SimPlantConfig(robot=robot))
    n = int(round(duration_s / PERIOD_S))
    answer, prep = np.zeros(n), np.zeros(n)
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        chain.go_live()
        next_t = time.perf_counter()
        for k in range(n):
            s = plant.measure()
            clock["t"] = s.t
            t0 = time.perf_counter()
            out = chain.answer(int(round(s.t * 1e9)), s.q, s.dq, s.effort)
            t1 = time.perf_counter()
            plant.step(np.zeros(2) if out is None else out[0])
            t2 = time.perf_counter()
            chain.after_send()
            t3 = time.perf_counter()
            chain.records.clear()
            answer[k], prep[k] = t1 - t0, t3 - t2
            if plant.exception is not None:
                answer, prep = answer[:k + 1], prep[:k + 1]
                break
            if pace:
                next_t += PERIOD_S
                wait = next_t - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
    finally:
        gc.enable()
        gc.unfreeze()
        chain.controller.close()
    out = {"answer": answer, "preparation": prep}
    out.update({k: np.asarray(v) for k, v in times.items()})
    out["final_state"] = plant.x.copy()
    return out


def _row(name: str, x: np.ndarray) -> str:
    ms = np.asarray(x) * 1e3
    q = np.percentile(ms, [50, 90, 99, 99.9])
    return f"  {name:12s} {q[0]:7.3f} {q[1]:7.3f} {q[2]:7.3f} {q[3]:7.3f} {ms.max():7.3f}   ({ms.size} calls)"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robots", nargs="+", default=["pendubot", "acrobot"])
    p.add_argument("--duration", type=float, default=10.0, help="simulated s per robot")
    p.add_argument("--no-pace", action="store_true", help="back to back instead of one per period")
    a = p.parse_args()
    for robot in a.robots:
        r = run(robot, a.duration, pace=not a.no_pace)
        print(f"{robot}: {r['answer'].size} samples, {'paced' if not a.no_pace else 'back to back'}; "
              "ms p50 / p90 / p99 / p99.9 / max")
        for name in ("answer", "estimator", "feedback", "supervisor", "preparation"):
            if name in r and r[name].size:
                print(_row(name, r[name]))
        x = r["final_state"]
        off = float(np.max(np.abs(wrap_angle(x[:2] - [np.pi, 0.0]))))
        print(f"  CPU per sample (answer + preparation, mean): "
              f"{1e3 * (r['answer'].mean() + r['preparation'].mean()):.3f} ms; at the end "
              f"{off:.3f} rad from upright")


if __name__ == "__main__":
    main()
