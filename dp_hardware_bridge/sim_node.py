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

Real-time mode (``lockstep`` false): a steady-clock timer every ``period_s`` steps the plant with
the newest ``/command`` and publishes the sample, stamped wall time at start + simulated time;
no ``/clock``.  Ticks later than two periods are counted in ``overruns``.

Events on ``/plant/events`` (one JSON object per message, always with ``kind``, ``t`` [s], ``k``):
``disturbance`` (``type`` jump / push / pulse / reset / reset_released, its fields, ``t_applied``),
``exception`` (``type``/``reason`` velocity or torque, ``joint``, ``value``, ``limit``, ``message``),
``missed_deadline`` (``waited_s``, ``missed_deadlines``), ``end`` (``reason`` duration or
exception, counters) and ``shutdown`` (counters, ``exception``).

Parameters: every ``SimPlantConfig`` and ``SimNodeConfig`` field; defaults from
``dp_hardware_bridge/config/sim_plant.yaml``.  ``-p`` values are parsed as YAML, so give the
disturbances JSON as a quoted string: ``-p "disturbances:='[{\"kind\": \"push\", ...}]'"``.

Ends (``done`` = True, so ``run_nodes`` exits and no further sample is published) when the
simulated time reaches ``duration_s`` (> 0), or on a safety exception if ``stop_on_exception``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import String

import dp_model
from dp_msgs_py import qos, topics
from dp_msgs_py.conversions import (
    arrays_to_joint_state,
    joint_state_to_arrays,
    json_default,
    ns_to_time,
    time_to_ns,
)
from dp_msgs_py.runtime import declare_dataclass, run_nodes

from .sim_plant import NODE_NAME, SimPlant, SimPlantConfig, yaml_defaults

#: Nanoseconds per second (stamps are compared as integer ns).
_NS = 1_000_000_000


@dataclass(frozen=True)
class SimNodeConfig:
    """Node-level parameters of ``SimPlantNode`` (wall-clock times in s)."""

    lockstep: bool = True
    lockstep_timeout_s: float = 0.5
    duration_s: float = 0.0
    startup_republish_s: float = 0.05
    stop_on_exception: bool = True


def _pick(values: dict[str, Any], cls: type) -> dict[str, Any]:
    names = {f.name for f in fields(cls)}
    return {k: v for k, v in values.items() if k in names}


class SimPlantNode(Node):
    """Node ``sim_plant``: ``SimPlant`` behind /joint_states, /command, /clock, /plant/events.

    Counters for tests and reports: ``samples`` (distinct samples published, = steps + 1),
    ``publishes`` (including startup republishes), ``commands``, ``stale_commands``,
    ``missed_deadlines``, ``overruns`` (real-time mode).  ``params`` overrides the model file.
    """

    def __init__(self, params: dp_model.BaseParams | None = None, **kw: Any) -> None:
        super().__init__(NODE_NAME, **kw)
        defaults = yaml_defaults()
        self.config: SimPlantConfig = declare_dataclass(
            self, SimPlantConfig, **_pick(defaults, SimPlantConfig))
        self.node_config: SimNodeConfig = declare_dataclass(
            self, SimNodeConfig, **_pick(defaults, SimNodeConfig))
        self.plant = SimPlant(self.config, params)
        nc = self.node_config
        self.done = False
        self.samples = 0
        self.publishes = 0
        self.commands = 0
        self.stale_commands = 0
        self.missed_deadlines = 0
        self.overruns = 0
        self._first_command = False
        self._tau = np.zeros(2)
        self._tau_stamp_ns = -1
        self._events_sent = 0
        self._wall_clock = Clock(clock_type=ClockType.STEADY_TIME)
        self._t0_ns = 0 if nc.lockstep else self.get_clock().now().nanoseconds
        self._pub_js = self.create_publisher(JointState, topics.JOINT_STATES, qos.CONTROL)
        self._pub_events = self.create_publisher(String, topics.PLANT_EVENTS, qos.RELIABLE)
        self._pub_clock = self.create_publisher(ClockMsg, topics.CLOCK, qos.CLOCK) if nc.lockstep else None
        self.create_subscription(JointState, topics.COMMAND, self._on_command, qos.CONTROL)
        if nc.lockstep:
            tick = max(1e-3, min(nc.startup_republish_s, nc.lockstep_timeout_s) / 2)
            self.create_timer(tick, self._watchdog, clock=self._wall_clock)
        else:
            self.create_timer(self.config.period_s, self._tick, clock=self._wall_clock)
        self._publish_sample(new=True)
        self.get_logger().info(
            f"{'lock-step' if nc.lockstep else 'real-time'} {self.config.robot} plant, params sha256 "
            f"{self.plant.params.sha256()[:12]}, x0 {self.plant.x.tolist()}")

    # -------------------------------------------------------- publishing

    @property
    def stamp_ns(self) -> int:
        """Stamp of the current sample, integer ns."""
        return self._t0_ns + int(round(self.plant.t * _NS))

    def _publish_sample(self, new: bool) -> None:
        s = self.plant.measure()
        stamp = ns_to_time(self.stamp_ns)
        if self._pub_clock is not None:
            self._pub_clock.publish(ClockMsg(clock=stamp))
        self._pub_js.publish(arrays_to_joint_state(stamp, s.q, s.dq, s.effort))
        self._last_pub_wall = time.monotonic()
        self.publishes += 1
        self.samples += int(new)

    def _event(self, ev: dict[str, Any]) -> None:
        self._pub_events.publish(String(data=json.dumps(ev, sort_keys=True, default=json_default)))

    def _flush_plant_events(self) -> None:
        for ev in self.plant.events[self._events_sent:]:
            self._event(ev)
        self._events_sent = len(self.plant.events)

    # -------------------------------------------------------- stepping

    def _advance(self, tau: np.ndarray) -> None:
        """Step the plant one period with ``tau`` (2,) N m and publish the new sample."""
        had_exception = self.plant.exception is not None
        self.plant.step(tau)
        self._publish_sample(new=True)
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
        self._event({"kind": "end", "reason": reason, "t": self.plant.t, "k": self.plant.k,
                     **self.counters()})

    def counters(self) -> dict[str, int]:
        return {"samples": self.samples, "publishes": self.publishes, "commands": self.commands,
                "stale_commands": self.stale_commands, "missed_deadlines": self.missed_deadlines,
                "overruns": self.overruns}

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
        if t_ns >= self._tau_stamp_ns:
            self._tau, self._tau_stamp_ns = tau, t_ns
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
            self._advance(self._tau)

    def _tick(self) -> None:
        """Real-time mode: one period with the newest command."""
        if self.done:
            return
        if time.monotonic() - self._last_pub_wall > 2 * self.config.period_s:
            self.overruns += 1
        self._advance(self._tau)

    def on_shutdown(self) -> None:
        """Called by ``run_nodes`` while the context is valid: report the run."""
        self._flush_plant_events()
        summary = {"kind": "shutdown", "t": self.plant.t, "k": self.plant.k,
                   "exception": self.plant.exception, **self.counters()}
        self._event(summary)
        self.get_logger().info(f"sim plant stopped: {summary}")


def main(args: list[str] | None = None) -> int:
    return run_nodes([SimPlantNode], args)


if __name__ == "__main__":
    raise SystemExit(main())
