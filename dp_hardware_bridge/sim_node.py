"""``dp-sim-plant``: the simulated CloudPendulum cell as a ROS 2 node (thin shell around SimPlant).

Topics: publishes ``/joint_states`` (sensor_msgs/JointState, CONTROL QoS; names shoulder, elbow;
position as the hardware reports it, hardware velocity, measured effort; header.stamp = sample
time), ``/clock`` (rosgraph_msgs/Clock, lock-step mode only) and ``/plant/events``
(std_msgs/String JSON, RELIABLE QoS: disturbances, safety exceptions, missed deadlines, end of
run); subscribes ``/command`` (JointState effort, CONTROL QoS).  The node itself never uses
sim time: its timers run on the steady (wall) clock.

Lock-step protocol (``lockstep`` true, the default; the contract every node is built against):

a) For sample k the plant publishes ``/clock`` = t_k, then ``/joint_states`` with stamp t_k
   (t_0 = 0; t_k+1 = t_k + the actual period, i.e. period_s unless jitter_s > 0).
b) Downstream nodes copy the stamp: estimator ``/state`` stamp = sample stamp; NMPC
   ``/nmpc/command`` stamp = ``/state`` stamp; supervisor ``/command`` stamp = the
   ``/nmpc/command`` stamp (its own zero commands carry the latest ``/state`` stamp).
c) A ``/command`` whose stamp (compared in integer nanoseconds) is >= t_k answers sample k: the
   plant steps one period with it (through its command-latency model) and publishes sample
   k+1 at once, inside the subscription callback.  A command with an older stamp is stale: it
   does not advance time (counted in ``stale_commands``).  The held command is the one with
   the newest stamp received.  If no answer arrives within ``lockstep_timeout_s`` of wall time
   after sample k was published, the plant steps with the held command, counts a missed
   deadline and publishes ``{"kind": "missed_deadline", ...}`` on ``/plant/events``.
d) Until the very first answering ``/command`` arrives, sample 0 (same stamp, same values) is
   republished with its ``/clock`` every ``startup_republish_s`` wall seconds, without advancing
   time and without counting misses.

The wall-clock watchdog for c) and d) ticks every min(startup_republish_s, lockstep_timeout_s) / 2.

Real-time mode (``lockstep`` false): every ``period_s`` the plant steps with the newest ``/command``
and publishes the sample, stamped wall time at start + simulated time; no ``/clock``.  By default
(``realtime_thread``) a loop thread of its own does this on an absolute schedule (slot k at
start + k * period_s, never re-based after a late tick, as the CloudPendulum bridge does), at
``realtime_priority`` (SCHED_FIFO if permitted, else nice -10, else normal; logged), and the node
asks ``run_nodes`` for the same priority for its executor thread (``executor_priority``).  A tick
started a whole period or more late is an overrun: the skipped slots are still simulated (the
plant keeps moving, as a real one does) but not published (``missed_periods``).
``realtime_thread`` false: an executor timer on the steady clock instead (the old behaviour;
ticks later than two periods are counted in ``overruns``).  ``realtime_gc`` (default true, loop
thread only): garbage collection frozen and disabled for the run, young generations collected
in the loop's idle time once the current sample is answered (``runtime.GcControl``).

Real-time timing (loop thread): per sample the publish time and the arrival of the first
``/command`` answering it (stamp equal to the sample's) are kept; ``late_answers`` counts samples
whose answer had not arrived when the next slot started.  At the end of the run one
``{"kind": "timing", ...}`` event carries the plant-side statistics over the samples from the
first answered one + 0.1 s: ``rate_hz``, ``period_mean_ms``/``period_sd_ms``/``period_max_ms``
(publish times), ``latency_p50_ms``/``latency_p99_ms``/``latency_max_ms`` (sample published ->
its answer received), ``late_answers``, ``unanswered``, ``start_late_p99_ms``/``start_late_max_ms``
(slot start vs schedule), ``overruns``, ``missed_periods``, ``samples``, ``priority``.

Events on ``/plant/events`` (one JSON object per message, always with ``kind``, ``t`` [s], ``k``):
``disturbance`` (``type`` a kind of ``dp_hardware_bridge.disturbances`` (jump / reset / push / pulse)
with its fields and ``t_applied``, or ``<kind>_released`` when a reset's hold ends),
``exception`` (``type``/``reason`` velocity or torque, ``joint``, ``value``, ``limit``, ``message``),
``missed_deadline`` (``waited_s``, ``missed_deadlines``), ``end`` (``reason`` duration or
exception, counters) and ``shutdown`` (counters, ``exception``).

Parameters: every ``SimPlantConfig`` and ``SimNodeConfig`` field, read-only, with its default
and description in the dataclass (``dp_hardware_bridge/config/sim_plant.yaml`` is generated
from them: ``python -m dp_bringup.params_files``).  ``-p`` values are parsed as YAML, so give the
disturbances JSON as a quoted string: ``-p "disturbances:='[{\"kind\": \"push\", ...}]'"``.

Ends (``done`` = True, so ``run_nodes`` exits and no further sample is published) when the
simulated time reaches ``duration_s`` (> 0), or on a safety exception if ``stop_on_exception``.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import String

import dp_model
from dp_model.settings import check_settings, setting
from dp_msgs_py import qos, topics
from dp_msgs_py.conversions import (
    joint_state_to_arrays,
    json_default,
    time_to_ns,
)
from dp_msgs_py.runtime import GcControl, declare_dataclass, run_nodes, set_thread_priority

from .sim_plant import NODE_NAME, SimPlant, SimPlantConfig

#: Nanoseconds per second (stamps are compared as integer ns).
_NS = 1_000_000_000


@dataclass(frozen=True)
class SimNodeConfig:
    """Node-level parameters of ``SimPlantNode`` (wall-clock times in s)."""

    lockstep: bool = setting(True, "publish /clock and advance on the answering /command "
                             "(else real time)")
    lockstep_timeout_s: float = setting(0.5, "wall time before a missed deadline", unit="s",
                                        min=0.0, min_exclusive=True)
    duration_s: float = setting(0.0, "simulated run length; 0 = forever", unit="s", min=0.0)
    startup_republish_s: float = setting(0.05, "wall period of sample-0 republishing before the "
                                         "first command", unit="s", min=0.0, min_exclusive=True)
    stop_on_exception: bool = setting(True, "a safety exception ends the run (as on the platform)")
    realtime_thread: bool = setting(True, "real-time mode: own loop thread (else an executor timer)")
    realtime_priority: int = setting(0, "SCHED_FIFO priority of the loop and executor threads; "
                                     "0 = normal", min=0, max=99)
    realtime_gc: bool = setting(True, "real-time loop thread: GC frozen, young generations in "
                                "idle time")

    def __post_init__(self) -> None:
        check_settings(self)


class SimPlantNode(Node):
    """Node ``sim_plant``: ``SimPlant`` behind /joint_states, /command, /clock, /plant/events.

    Counters for tests and reports: ``samples`` (distinct samples published, = steps + 1),
    ``publishes`` (including startup republishes), ``commands``, ``stale_commands``,
    ``missed_deadlines``, ``overruns``, ``missed_periods``, ``late_answers`` (real-time mode).
    ``params`` overrides the model file.
    """

    def __init__(self, params: dp_model.BaseParams | None = None, **kw: Any) -> None:
        super().__init__(NODE_NAME, **kw)
        self.config: SimPlantConfig = declare_dataclass(self, SimPlantConfig)
        self.node_config: SimNodeConfig = declare_dataclass(self, SimNodeConfig)
        self.plant = SimPlant(self.config, params)
        nc = self.node_config
        self.done = False
        self.samples = 0
        self.publishes = 0
        self.commands = 0
        self.stale_commands = 0
        self.missed_deadlines = 0
        self.overruns = 0
        self.missed_periods = 0
        self.late_answers = 0
        self.priority = "normal priority"
        self._first_command = False
        self._cmd: tuple[np.ndarray, int] = (np.zeros(2), -1)   # newest command, its stamp (one tuple:
        self._events_sent = 0                                    # replaced atomically across threads)
        self._wall_clock = Clock(clock_type=ClockType.STEADY_TIME)
        self._t0_ns = 0 if nc.lockstep else self.get_clock().now().nanoseconds
        self._pub_js = self.create_publisher(JointState, topics.JOINT_STATES, qos.CONTROL)
        self._pub_events = self.create_publisher(String, topics.PLANT_EVENTS, qos.RELIABLE)
        self._pub_clock = self.create_publisher(ClockMsg, topics.CLOCK, qos.CLOCK) if nc.lockstep else None
        self._js = JointState()                 # one message of each kind, refilled per sample
        self._js.name = list(topics.JOINT_NAMES)
        self._clock_msg = ClockMsg()
        self.create_subscription(JointState, topics.COMMAND, self._on_command, qos.CONTROL)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._timing: _Timing | None = None
        self._late = 0.0
        self.executor_priority = 0 if nc.lockstep else int(nc.realtime_priority)
        if nc.lockstep:
            tick = max(1e-3, min(nc.startup_republish_s, nc.lockstep_timeout_s) / 2)
            self.create_timer(tick, self._watchdog, clock=self._wall_clock)
        elif not nc.realtime_thread:
            self.create_timer(self.config.period_s, self._tick, clock=self._wall_clock)
        mode = "lock-step" if nc.lockstep else ("real-time (loop thread)" if nc.realtime_thread
                                                 else "real-time (executor timer)")
        self.get_logger().info(
            f"{mode} {self.config.robot} plant, params sha256 "
            f"{self.plant.params.sha256()[:12]}, x0 {self.plant.x.tolist()}")
        if not nc.lockstep and nc.realtime_thread:
            n = int(round(nc.duration_s / self.config.period_s)) + 2 if nc.duration_s > 0 else 1 << 18
            self._timing = _Timing(min(n, 1 << 22))
            self._thread = threading.Thread(target=self._rt_loop, name="sim_plant_loop", daemon=True)
            self._thread.start()
        else:
            self._publish_sample(new=True)

    # -------------------------------------------------------- publishing

    @property
    def stamp_ns(self) -> int:
        """Stamp of the current sample, integer ns."""
        return self._t0_ns + int(round(self.plant.t * _NS))

    def _publish_sample(self, new: bool) -> None:
        s = self.plant.measure()
        sec, nsec = divmod(self.stamp_ns, _NS)
        if self._pub_clock is not None:
            c = self._clock_msg.clock
            c.sec, c.nanosec = sec, nsec
            self._pub_clock.publish(self._clock_msg)
        m = self._js
        m.header.stamp.sec, m.header.stamp.nanosec = sec, nsec
        q, dq, e = s.q, s.dq, s.effort
        m.position = [float(q[0]), float(q[1])]
        m.velocity = [float(dq[0]), float(dq[1])]
        m.effort = [float(e[0]), float(e[1])]
        self._last_pub_wall = now = time.monotonic()
        if self._timing is not None and new:
            self._timing.published(self.samples, self.stamp_ns, now, self._late)
        self._pub_js.publish(m)
        self.publishes += 1
        self.samples += int(new)

    def _event(self, ev: dict[str, Any]) -> None:
        self._pub_events.publish(String(data=json.dumps(ev, sort_keys=True, default=json_default)))

    def _flush_plant_events(self) -> None:
        for ev in self.plant.events[self._events_sent:]:
            self._event(ev)
        self._events_sent = len(self.plant.events)

    # -------------------------------------------------------- stepping

    def _advance(self, tau: np.ndarray, publish: bool = True) -> None:
        """Step the plant one period with ``tau`` (2,) N m and publish the new sample."""
        had_exception = self.plant.exception is not None
        self.plant.step(tau)
        if publish:
            self._publish_sample(new=True)
        if len(self.plant.events) > self._events_sent:
            self._flush_plant_events()
        nc = self.node_config
        if self.plant.exception is not None and not had_exception:
            self.get_logger().error(f"safety exception: {self.plant.exception}")
            if nc.stop_on_exception:
                self._finish("exception")
        if nc.duration_s > 0 and self.plant.t >= nc.duration_s - 1e-9 and not self.done:
            self._finish("duration")

    def _finish(self, reason: str) -> None:
        self.done = True
        if self._timing is not None:
            self._event({"kind": "timing", "t": self.plant.t, "k": self.plant.k, **self.timing_stats()})
        self._event({"kind": "end", "reason": reason, "t": self.plant.t, "k": self.plant.k,
                     **self.counters()})

    def counters(self) -> dict[str, int]:
        return {"samples": self.samples, "publishes": self.publishes, "commands": self.commands,
                "stale_commands": self.stale_commands, "missed_deadlines": self.missed_deadlines,
                "overruns": self.overruns, "missed_periods": self.missed_periods,
                "late_answers": self.late_answers}

    def timing_stats(self) -> dict[str, Any]:
        """Plant-side real-time statistics (module docstring); {} outside the loop-thread mode."""
        if self._timing is None:
            return {}
        return {**self._timing.stats(self.config.period_s), "overruns": self.overruns,
                "missed_periods": self.missed_periods, "priority": self.priority}

    def _on_command(self, msg: JointState) -> None:
        if self.done:
            return
        try:
            _, _, _, tau = joint_state_to_arrays(msg)
        except ValueError as e:
            self.get_logger().warning(f"ignoring /command: {e}", throttle_duration_sec=1.0)
            return
        if tau is None or not np.all(np.isfinite(tau)):
            self.get_logger().warning("ignoring /command without 2 finite efforts", throttle_duration_sec=1.0)
            return
        self.commands += 1
        t_ns = time_to_ns(msg.header.stamp)
        if self._timing is not None:
            self._timing.answer(t_ns, time.monotonic())
        if t_ns >= self._cmd[1]:
            self._cmd = (tau, t_ns)
        if not self.node_config.lockstep:
            return
        if t_ns < self.stamp_ns:
            self.stale_commands += 1
            return
        self._first_command = True
        self._advance(tau)

    def _watchdog(self) -> None:
        """Lock-step wall-clock watchdog: startup republishing and missed deadlines."""
        if self.done:
            return
        waited = time.monotonic() - self._last_pub_wall
        nc = self.node_config
        if not self._first_command:
            if waited >= nc.startup_republish_s:
                self._publish_sample(new=False)
            return
        if waited >= nc.lockstep_timeout_s:
            self.missed_deadlines += 1
            self._event({"kind": "missed_deadline", "t": self.plant.t, "k": self.plant.k,
                         "waited_s": waited, "missed_deadlines": self.missed_deadlines})
            self._advance(self._cmd[0])

    def _tick(self) -> None:
        """Real-time mode, executor timer: one period with the newest command."""
        if self.done:
            return
        if time.monotonic() - self._last_pub_wall > 2 * self.config.period_s:
            self.overruns += 1
        self._advance(self._cmd[0])

    def _rt_loop(self) -> None:
        """Real-time mode, loop thread: absolute schedule, slot k at start + k * period."""
        nc, period = self.node_config, self.config.period_s
        self.priority, _ = set_thread_priority(nc.realtime_priority)
        if nc.realtime_priority > 0:
            log = self.get_logger()
            if self.priority.startswith("SCHED_FIFO"):
                log.info(f"loop thread: {self.priority}")
            else:
                log.warning(f"loop thread: {self.priority}")
        gc_ctl = GcControl() if nc.realtime_gc else None
        if gc_ctl is not None:
            gc_ctl.start()
        mono, sleep = time.monotonic, time.sleep
        try:
            next_t = mono()
            self._publish_sample(new=True)
            while not self.done and not self._stop.is_set():
                next_t += period
                now = mono()
                if now < next_t:
                    if (gc_ctl is not None and next_t - now > 0.3 * period
                            and self._cmd[1] >= self.stamp_ns):
                        gc_ctl.idle()        # young generations: sample answered, nothing due
                        now = mono()
                    if now < next_t:
                        sleep(next_t - now)
                    now = mono()
                late = now - next_t
                if late >= period:           # whole slots missed: simulate them, publish the current one
                    skipped = int(late // period)
                    self.overruns += 1
                    for _ in range(skipped):
                        if self.done:
                            break
                        self._advance(self._cmd[0], publish=False)
                        self.missed_periods += 1
                    next_t += skipped * period
                    late -= skipped * period
                    if self.done:
                        break
                tau, stamp = self._cmd
                if 0 <= stamp < self.stamp_ns:
                    self.late_answers += 1
                self._late = late
                self._advance(tau)
        except Exception as e:  # noqa: BLE001 - end the run (done), never a silent dead thread
            try:
                self.get_logger().error(f"real-time loop failed: {type(e).__name__}: {e}")
                if not self.done:
                    self._finish("exception")
            except Exception:  # noqa: BLE001 - context already shut down
                self.done = True
        finally:
            if gc_ctl is not None:
                gc_ctl.stop()

    @property
    def loop_thread(self) -> bool:
        """True in real-time mode with the loop thread."""
        return self._thread is not None

    def stop_loop(self, timeout_s: float = 1.0) -> None:
        """Stop the real-time loop thread (idempotent)."""
        self._stop.set()
        th = self._thread
        if th is not None and th.is_alive() and th is not threading.current_thread():
            th.join(timeout=timeout_s)

    def destroy_node(self) -> None:
        self.stop_loop()
        super().destroy_node()

    def on_shutdown(self) -> None:
        """Called by ``run_nodes`` while the context is valid: report the run."""
        self.stop_loop()
        if self._timing is not None and not self.done:
            self._event({"kind": "timing", "t": self.plant.t, "k": self.plant.k, **self.timing_stats()})
        self._flush_plant_events()
        summary = {"kind": "shutdown", "t": self.plant.t, "k": self.plant.k,
                   "exception": self.plant.exception, **self.counters()}
        self._event(summary)
        self.get_logger().info(f"sim plant stopped: {summary}")


class _Timing:
    """Publish time and first-answer time per sample (ring of ``n``), for ``timing_stats``."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.pub = np.full(n, np.nan)
        self.ans = np.full(n, np.nan)
        self.late = np.full(n, np.nan)
        self.count = 0
        self._recent: dict[int, int] = {}     # stamp ns -> sample index, the last few samples

    def published(self, k: int, stamp_ns: int, t: float, late: float) -> None:
        """Sample ``k`` with ``stamp_ns`` is being published at monotonic ``t``, ``late`` s late."""
        i = k % self.n
        self.pub[i], self.ans[i], self.late[i] = t, np.nan, late
        self.count = k + 1
        recent = self._recent
        recent[stamp_ns] = k
        if len(recent) > 8:
            del recent[next(iter(recent))]

    def answer(self, stamp_ns: int, t: float) -> None:
        k = self._recent.get(stamp_ns)
        if k is not None:
            i = k % self.n
            if self.ans[i] != self.ans[i]:   # nan: the first answer
                self.ans[i] = t

    def stats(self, period_s: float) -> dict[str, Any]:
        n = min(self.count, self.n)
        order = np.arange(self.count - n, self.count) % self.n
        pub, ans, late = self.pub[order], self.ans[order], self.late[order]
        answered = np.flatnonzero(np.isfinite(ans))
        if len(answered) < 3:
            return {"samples": 0}
        first = answered[0] + int(round(0.1 / period_s))
        pub, ans, late = pub[first:], ans[first:], late[first:]
        if len(pub) < 3:
            return {"samples": 0}
        per = np.diff(pub)
        lat = ans - pub
        ok = np.isfinite(lat)
        lat_ms = lat[ok] * 1e3
        pct = (lambda q: float(np.percentile(lat_ms, q))) if len(lat_ms) else (lambda q: float("nan"))
        # answered in time = before the next sample's publish
        late_ans = int(np.sum(~(ans[:-1] <= pub[1:])))
        return {"samples": int(len(pub)), "rate_hz": float((len(pub) - 1) / (pub[-1] - pub[0])),
                "period_mean_ms": float(per.mean() * 1e3), "period_sd_ms": float(per.std() * 1e3),
                "period_max_ms": float(per.max() * 1e3),
                "latency_p50_ms": pct(50), "latency_p99_ms": pct(99),
                "latency_max_ms": float(lat_ms.max()) if len(lat_ms) else float("nan"),
                "late_answers": late_ans, "unanswered": int(np.sum(~ok)),
                "start_late_p99_ms": float(np.percentile(late, 99) * 1e3),
                "start_late_max_ms": float(late.max() * 1e3)}


def main(args: list[str] | None = None) -> int:
    return run_nodes([SimPlantNode], args)


if __name__ == "__main__":
    raise SystemExit(main())
