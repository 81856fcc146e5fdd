"""The real-time bridge swing-up in virtual time: what sample-time errors do to the pendubot.

Replays ``tests/test_cloudpendulum_swingup.py`` without ROS and without the wall clock: the
bridge's ``BridgeLoop`` and ``CloudPendulumSession`` on a ``FakeClient`` (``--cycle-ms``
internal cycle, default 1; default realism) whose clock is a virtual one.  Each request costs
``--call-ms`` (x U(0.5, 1.5)); each sleep of the loop wakes ``--jitter-ms`` late on average
(exponential: the scheduling jitter of a shared machine); the graph (estimator, RTI feedback,
preparation) answers ``--graph-ms`` after the reading (x U(0.7, 1.3)), before the 0.8-period
deadline.  The phase of the bridge's 5-ms grid against the cell's cycle is swept (``--phases``).

A reading shows the cell's state at its last internal cycle, stamped at the request: the stamp
is up to one cycle late.  ``--true-time`` gives the estimator the plant's sample times instead (an
oracle, to show what the error costs).  Per run: whether the first swing-up ends upright
(|q1 - pi|, |q2| < 0.1 rad, |dq| < 1 rad/s at the end of a 7-s booking, plain RTI as in the
test before retries were allowed), and the p95 of the estimate's velocity error over
0.6-1.5 s (the whip before the catch).

    .venv/bin/python benchmarks/bridge_replica.py [--robot pendubot] [--seeds 0 1 2 3] [--phases 5]
        [--cycle-ms 1] [--true-time] [--jitter-ms 0.3]

Measured 2026-12-13 (pendubot, seeds 0-3, 5 phases): first swing-up upright 8/20 (velocity
error p95 0.84 rad/s); --true-time 18/20 (0.19); --jitter-ms 0 17/20 (0.20); --cycle-ms 0.25
16/20 (0.35); acrobot 5/20 (1.05).
"""

from __future__ import annotations

import argparse
import math

import numpy as np

import dp_hardware_bridge.fake_client as fake_client
import dp_model
from dp_estimator import EstimatorConfig, VelocityEstimator
from dp_hardware_bridge.cloudpendulum import BridgeConfig, BridgeLoop, CloudPendulumSession, Secret
from dp_hardware_bridge.sim_plant import SimPlantConfig
from dp_model import wrap_angle
from dp_nmpc.config import load_config
from dp_nmpc.rti import RtiController
from dp_reference.reference_file import shipped_reference_path


class VirtualClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def monotonic(self) -> float:
        return self.t

    def time_ns(self) -> int:
        return int(round(self.t * 1e9))


def run(seed: int, grid_offset_s: float, a: argparse.Namespace) -> tuple[bool, float]:
    """One booking; (first swing-up ends upright, velocity error p95 before the catch)."""
    period, wait, robot = a.period_ms * 1e-3, 0.8, a.robot
    clock = VirtualClock()
    rng = np.random.default_rng(seed + 1000)
    sample_t = [0.0]

    class Client(fake_client.FakeClient):
        def _request(self, name, session):
            clock.t += a.call_ms * 1e-3 * (0.5 + rng.random())
            if name == "set_impedance_controller_params":
                clock.t += grid_offset_s          # phase of the bridge grid against the cell cycle
            return super()._request(name, session)

        def get_position(self, session):
            out = super().get_position(session)
            sample_t[0] = self._t0 + self.plant.t  # the instant this reading shows
            return out

    plant = SimPlantConfig(period_s=a.cycle_ms * 1e-3, substeps=max(1, round(a.cycle_ms * 2)), seed=seed)
    client = Client(plant, robot=robot, monotonic=clock.monotonic, sleep=lambda d: None)
    cfg = BridgeConfig(experiment_type=robot.capitalize(), experiment_time_s=7.0, control_period_s=period,
                       answer_wait_periods=wait)
    session = CloudPendulumSession(client, Secret(fake_client.VALID_TOKEN), cfg,
                                   monotonic=clock.monotonic, wall_ns=clock.time_ns)
    config = load_config(robot, "compliant", control_period_s=period, latency_compensation_s=period)
    ctrl = RtiController.from_files(dp_model.shipped_params_path(),
                                    shipped_reference_path(robot, "compliant"), robot, "compliant",
                                    config=config)
    est = VelocityEstimator(EstimatorConfig())
    live = [False]
    log: list[tuple[float, float, float, float, float]] = []

    def command(r, deadline):
        t = sample_t[0] if a.true_time else r.stamp_ns * 1e-9
        q, dq = est.update(t, r.q, r.dq, r.tau)
        clock.t += a.graph_ms * 1e-3 * (0.7 + 0.6 * rng.random())
        u = np.zeros(2)
        if live[0]:
            u, _ = ctrl.feedback(r.stamp_ns * 1e-9, np.concatenate([q, dq]))
            ctrl.prepare()
            log.append((r.stamp_ns * 1e-9, *(dq - client.plant.x[2:])))
        return np.asarray(u, dtype=float), r.stamp_ns

    def sleep(d: float) -> None:
        clock.t += max(d, 0.0) + (rng.exponential(a.jitter_ms * 1e-3) if a.jitter_ms > 0 else 0.0)

    loop = BridgeLoop(session, command, sleep=sleep, on_live=lambda r: live.__setitem__(0, True))
    loop.run()
    x = client.plant.x
    e1, e2 = abs(float(wrap_angle(x[0] - math.pi))), abs(float(wrap_angle(x[1])))
    ok = loop.reason == "end_of_booking" and e1 < 0.1 and e2 < 0.1 and float(np.max(np.abs(x[2:]))) < 1.0
    L = np.array(log)
    tt = L[:, 0] - L[0, 0]
    m = (tt > 0.6) & (tt < 1.5)
    return ok, float(np.percentile(np.abs(L[m, 1:3]), 95))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="pendubot", choices=["pendubot", "acrobot"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    ap.add_argument("--phases", type=int, default=5, help="grid phases per seed, spread over 1 ms")
    ap.add_argument("--true-time", action="store_true", help="the estimator gets the true sample times")
    ap.add_argument("--jitter-ms", type=float, default=0.3)
    ap.add_argument("--call-ms", type=float, default=0.1)
    ap.add_argument("--graph-ms", type=float, default=1.5)
    ap.add_argument("--cycle-ms", type=float, default=1.0, help="the fake cell's internal cycle")
    ap.add_argument("--period-ms", type=float, default=5.0)
    a = ap.parse_args()
    oks, p95s = [], []
    for seed in a.seeds:
        row = ""
        for i in range(a.phases):
            ok, p95 = run(seed, i / a.phases * a.cycle_ms * 1e-3, a)
            oks.append(ok)
            p95s.append(p95)
            row += "." if ok else "X"
        print(f"seed {seed}: {row}", flush=True)
    what = "true sample times" if a.true_time else "stamps"
    print(f"{a.robot}, cell cycle {a.cycle_ms:g} ms, {what}, jitter {a.jitter_ms:g} ms: "
          f"first swing-up upright {sum(oks)}/{len(oks)}; "
          f"velocity error p95 before the catch: mean {np.mean(p95s):.3f}, "
          f"median {np.median(p95s):.3f} rad/s")


if __name__ == "__main__":
    main()
