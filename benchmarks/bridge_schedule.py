"""Wall-clock accuracy of the bridge's fixed-latency schedule (``BridgeLoop``, ``fixed_latency``).

The schedule's logic (send at the deadline, deadlines on one absolute grid) is tested on a
virtual clock (``tests/test_cloudpendulum_startup.py``); how closely a real sleep keeps it is a
property of the machine and its load, so it is measured here and not asserted in a test.

Each run is one booking of ``--duration`` s on a ``FakeClient`` answering at once, the command
source answering at once too, at ``--period-ms`` with ``--wait`` periods of fixed latency, the loop
thread at SCHED_FIFO ``--priority`` where permitted (0: not raised).  Prints, pooled over the
runs, in ms: the hold (send - answer; the target is ``wait * period``) p10 / p50 / p90 and its
p90 - p10 spread, and each send's offset from the first send's grid (minus the median offset)
p50 / p90 / p99 / max, each also as a share of the period; and the host's CPU steal meanwhile.

    .venv/bin/python benchmarks/bridge_schedule.py [--runs 5] [--duration 1.0] [--priority 50]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from dp_hardware_bridge.cloudpendulum import BridgeConfig, BridgeLoop, CloudPendulumSession, Secret
from dp_hardware_bridge.fake_client import VALID_TOKEN, FakeClient
from dp_hardware_bridge.sim_plant import SimPlantConfig
from dp_msgs_py.runtime import CpuSteal, restore_thread_priority, set_thread_priority


def one_run(period_s: float, wait: float, duration_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(hold s, grid offset s) of every send of one booking on the wall clock."""
    client = FakeClient(SimPlantConfig(period_s=0.001, substeps=2), robot="acrobot")
    answered: list[float] = []

    def source(r, deadline):
        answered.append(time.monotonic() - client._t0)
        return [0.0, 0.002], r.stamp_ns

    config = BridgeConfig(experiment_type="Acrobot", experiment_time_s=duration_s, record=False,
                          control_period_s=period_s, answer_wait_periods=wait, live_after_answers=0)
    session = CloudPendulumSession(client, Secret(VALID_TOKEN), config, log=lambda lv, t: None)
    BridgeLoop(session, source).run()
    t_set = np.array([t[0] for t in client.torque_log[1:-1]])
    hold = t_set - np.array(answered[:t_set.size])
    off = t_set - np.round((t_set - t_set[0]) / period_s) * period_s
    return hold, np.abs(off - np.median(off))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--duration", type=float, default=1.0, help="booking per run (s)")
    ap.add_argument("--period-ms", type=float, default=5.0)
    ap.add_argument("--wait", type=float, default=0.6, help="answer wait (periods)")
    ap.add_argument("--priority", type=int, default=50, help="SCHED_FIFO priority where permitted (0: none)")
    a = ap.parse_args()
    period = a.period_ms * 1e-3
    done, prio = set_thread_priority(a.priority)
    holds, offs = [], []
    try:
        with CpuSteal() as steal:
            for _ in range(a.runs):
                h, o = one_run(period, a.wait, a.duration)
                holds.append(h)
                offs.append(o)
    finally:
        restore_thread_priority(prio)
    hold, off = np.concatenate(holds) * 1e3, np.concatenate(offs) * 1e3
    p = a.period_ms
    print(f"{a.runs} runs x {a.duration:g} s, period {p:g} ms, wait {a.wait:g} periods "
          f"(target hold {a.wait * p:.3f} ms), {done}, {steal.describe()}, {hold.size} sends")
    h10, h50, h90 = np.percentile(hold, [10, 50, 90])
    print(f"hold ms:       p10 {h10:.3f}  p50 {h50:.3f}  p90 {h90:.3f}  "
          f"spread p90-p10 {h90 - h10:.3f} ({(h90 - h10) / p:.3f} of the period)")
    o50, o90, o99 = np.percentile(off, [50, 90, 99])
    print(f"grid offset ms: p50 {o50:.3f}  p90 {o90:.3f} ({o90 / p:.3f} of the period)  "
          f"p99 {o99:.3f}  max {off.max():.3f}")


if __name__ == "__main__":
    main()
