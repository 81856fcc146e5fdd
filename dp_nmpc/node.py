"""``dp-nmpc``: /state + latched /reference -> RtiController -> /nmpc/command, /nmpc/diagnostics.

Node ``nmpc``. Parameters (``NmpcNodeConfig``): ``robot``, ``mode``, ``params_file`` ("" = the
shipped cell-203 model), ``config_file`` ("" = ``dp_nmpc/config/{robot}.yaml``),
``control_period_s`` (0 = the config's), ``config_overrides`` (JSON object of ``NmpcConfig``
fields), ``start_on_first_state``, ``recovery`` (wrap the controller in ``recovery.RecoveringController``:
swing-up / hold / brake-and-restart; transitions published on ``/controller/mode``, std_msgs/String
JSON ``{t, from, to, reason}``), ``recovery_overrides`` (JSON object of ``RecoveryConfig`` fields),
``adaptation`` (with ``recovery``: ``adapt.AdaptiveController``, online identification and
re-planning; each finished identification is published on ``/controller/mode`` as
``{"adaptation": {...}}``, and an adopted model on ``/controller/model``, latched, for the
estimator),
``adaptation_overrides`` (JSON object of ``AdaptationConfig`` fields),
``torque_live_topic`` (hardware: "" = not used; e.g. the CloudPendulum bridge's
``/hardware/torque_live``, std_msgs/Bool, transient local), ``realtime_priority`` (SCHED_FIFO
priority of the executor thread under ``run_nodes``, 0 = normal).

Reference: ``/reference`` (JointTrajectory) and ``/reference/info`` (String JSON with robot,
mode, params_sha256), both transient-local. When both have arrived, the info is checked against
this node's robot, mode and the sha256 of its parameters; a mismatch is refused with an error
log line naming the field, and the node then publishes nothing at all. An accepted reference
builds the ``RtiController`` once (compiling or loading the cached .so; seconds the first time).
The ``/nmpc/command`` publisher is created only then, so its appearance in the graph means "the
controller is ready": the CloudPendulum bridge (``require_publishers``) books the cell only
after it, and the build does not compete with a running control loop for the CPU
(docs/decisions/0013-controller-before-booking.md).

Per /state (lock-step contract: every output carries the /state stamp):
``feedback`` -> publish ``/nmpc/command`` -> publish ``/nmpc/diagnostics`` -> ``prepare``.
The reference clock starts on the first /state after the controller is ready
(``start_on_first_state``) or on the ``~/start`` service (std_srvs/Trigger); with
``torque_live_topic`` instead on the first /state after that topic says true (the bridge forwards
commands to the cell from then on, so the swing-up does not start behind its reference), and
it stops (zero commands) when it says false.  Until then each /state is answered with a zero
command and no diagnostics. A nonzero solver status gives a zero
command (the controller's rule) and is counted; any exception in the callback gives a zero
command and an error log line, never a dead node.  While the controller is ``recording``
(the startup's excitation), ``/joint_states``' positions are kept by stamp (the last 64) and
handed to its ``observe_position`` before the feedback of the /state with that stamp
(docs/decisions/0029-startup-record-whole-and-on-time.md).

Diagnostics (``DIAGNOSTICS_FIELDS``): ``preparation_time_s`` is the preparation that set up the
QP this feedback solved (run after the previous update), so ``solve_time_s`` = that preparation
+ this feedback = one full RTI iteration. ``mode`` is 0 while tracking the swing-up, 1 once the
reference index is in the upright hold (with ``recovery``: the recovery mode code, 2 = braking).

Garbage collection: automatic GC is disabled and the heap frozen once the controller is built
(a GC pause costs several control periods: docs/decisions/0020-gc-off-the-control-path.md);
generation 0 is collected after ``prepare`` when it has grown, which is off the
measurement-to-command path.
"""

from __future__ import annotations

import gc
import json
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64MultiArray, String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

import dp_model
from dp_model.robots import ROBOTS
from dp_model.settings import check_settings, setting
from dp_msgs_py import (
    command_to_joint_state,
    diagnostics_to_msg,
    joint_state_to_arrays,
    qos,
    time_to_seconds,
    topics,
    trajectory_to_reference,
)
from dp_msgs_py.runtime import declare_dataclass, run_nodes

from .config import NmpcConfig, load_config
from .factory import build_controller
from .interface import Controller, Diagnostics, Status

#: Collect GC generation 0 after ``prepare`` once it holds this many objects.
GC_GEN0_THRESHOLD = 2000


def _json_object(text: str, name: str) -> None:
    try:
        ok = isinstance(json.loads(text or "{}"), dict)
    except json.JSONDecodeError as e:
        raise ValueError(f"NmpcNodeConfig.{name}: not JSON ({e})") from None
    if not ok:
        raise ValueError(f"NmpcNodeConfig.{name}: expected a JSON object of config fields")


#: raw samples kept for their /state (it follows within a few samples)
_RAW_KEPT = 64


@dataclass(frozen=True)
class NmpcNodeConfig:
    """Parameters of node ``nmpc`` (read-only: the controller is built once)."""

    robot: str = setting("pendubot", "robot", choices=tuple(ROBOTS))
    mode: str = setting("compliant", "compliant or assisted", choices=("compliant", "assisted"))
    params_file: str = setting("", "controller model (\"\" = dp_model/params/cell203.yaml)")
    config_file: str = setting("", "NMPC robot file (\"\" = dp_nmpc/config/{robot}.yaml)")
    control_period_s: float = setting(0.0, "expected update period; 0 = the config's", unit="s",
                                      min=0.0)
    config_overrides: str = setting("{}", "JSON object of NmpcConfig fields")
    start_on_first_state: bool = setting(True, "start the reference clock on the first /state")
    recovery: bool = setting(False, "wrap in RecoveringController (brake and restart on loss)")
    recovery_overrides: str = setting("{}", "JSON object of RecoveryConfig fields")
    adaptation: bool = setting(False, "with recovery: online identification + re-planning")
    adaptation_overrides: str = setting("{}", "JSON object of AdaptationConfig fields")
    startup: bool = setting(True, "with recovery: identify the cell before the first swing-up as "
                            "the robot file's startup: section says (false = never)")
    startup_overrides: str = setting("{}", "JSON object of StartupConfig fields (enables it)")
    torque_live_topic: str = setting("", "std_msgs/Bool topic: start the clock when torque is "
                                     "live; \"\" = off")
    realtime_priority: int = setting(0, "SCHED_FIFO priority of the executor thread (run_nodes); "
                                     "0 = normal", min=0, max=99)

    def __post_init__(self) -> None:
        check_settings(self)
        for name in ("config_overrides", "recovery_overrides", "adaptation_overrides", "startup_overrides"):
            _json_object(getattr(self, name), name)


class NmpcNode(Node):
    """Thin shell around ``RtiController``. Counters: ``updates``, ``failures``, ``errors``."""

    def __init__(self, **kw: Any) -> None:
        super().__init__("nmpc", **kw)
        self.node_config = cfg = declare_dataclass(self, NmpcNodeConfig)
        self.params = dp_model.load_params(cfg.params_file or dp_model.shipped_params_path())
        overrides = json.loads(cfg.config_overrides or "{}")
        if not isinstance(overrides, dict):
            raise ValueError("nmpc: parameter 'config_overrides' must be a JSON object")
        if cfg.control_period_s > 0:
            overrides["control_period_s"] = cfg.control_period_s
        self.nmpc_config: NmpcConfig = load_config(cfg.robot, cfg.mode, cfg.config_file or None,
                                                   **overrides)
        self.controller: Controller | None = None
        self.refused: str | None = None          # reason, once a reference was refused
        self.started = False
        self.torque_live = False
        self.executor_priority = int(cfg.realtime_priority)
        self.updates = 0
        self.failures = 0
        self.errors = 0
        self._traj: JointTrajectory | None = None
        self._info: dict[str, Any] | None = None
        self._prep_time_s = 0.0
        self._gc_was_enabled = gc.isenabled()
        self._cmd_pub: Any = None                # created once the controller is ready
        self._diag_pub = self.create_publisher(Float64MultiArray, topics.NMPC_DIAGNOSTICS, qos.RELIABLE)
        self._mode_pub = self.create_publisher(String, topics.CONTROLLER_MODE, qos.RELIABLE)
        self._model_pub = self.create_publisher(String, topics.CONTROLLER_MODEL, qos.LATCHED)
        self.create_subscription(JointState, topics.STATE, self._on_state, qos.CONTROL)
        # The raw samples' positions by stamp, for a controller that fits them (the startup's
        # identification: /state's are filtered through the estimator's model; decision 0029).
        self._raw_q: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()
        self.create_subscription(JointState, topics.JOINT_STATES, self._on_raw, qos.CONTROL)
        self.create_subscription(JointTrajectory, topics.REFERENCE, self._on_reference, qos.LATCHED)
        self.create_subscription(String, topics.REFERENCE_INFO, self._on_reference_info, qos.LATCHED)
        self.create_service(Trigger, "~/start", self._on_start)
        if cfg.torque_live_topic:
            self.create_subscription(Bool, cfg.torque_live_topic, self._on_torque_live, qos.LATCHED)
        self.get_logger().info(
            f"{cfg.robot}/{cfg.mode}, params sha256 {self.params.sha256()[:12]}, "
            f"period {self.nmpc_config.control_period_s * 1e3:.2f} ms; waiting for /reference")

    # -------------------------------------------------------- reference

    def _on_reference(self, msg: JointTrajectory) -> None:
        self._traj = msg
        self._try_build()

    def _on_reference_info(self, msg: String) -> None:
        try:
            info = json.loads(msg.data)
            if not isinstance(info, dict):
                raise ValueError("not a JSON object")
        except ValueError as e:
            self._refuse(f"/reference/info is not a JSON object ({e})")
            return
        self._info = info
        self._try_build()

    def _refuse(self, reason: str) -> None:
        self.refused = reason
        self.get_logger().error(f"refusing the reference: {reason}; publishing nothing")

    def check_reference_info(self, info: dict[str, Any]) -> str | None:
        """None if ``info`` belongs to this node's robot, mode and parameters, else the reason."""
        cfg = self.node_config
        own = {"robot": cfg.robot, "mode": cfg.mode, "params_sha256": self.params.sha256()}
        for field, mine in own.items():
            theirs = info.get(field)
            if theirs != mine:
                if field == "params_sha256":
                    return (f"field 'params_sha256' of /reference/info is {str(theirs)[:12]}..., "
                            f"but this NMPC's parameters ({cfg.params_file or 'shipped cell203'}) "
                            f"have sha256 {mine[:12]}...: the reference was computed for another model")
                return f"field '{field}' of /reference/info is {theirs!r}, but this NMPC is {mine!r}"
        return None

    def _try_build(self) -> None:
        if self._traj is None or self._info is None:
            return
        if self.controller is not None:
            self.get_logger().warning("a new /reference arrived while running: ignored (restart the node)")
            return
        reason = self.check_reference_info(self._info)
        if reason is None:
            try:
                X, U, dt = trajectory_to_reference(self._traj)
            except ValueError as e:
                reason = f"/reference is malformed: {e}"
        if reason is not None:
            self._refuse(reason)
            self.controller = None
            return
        self.refused = None
        t0 = time.perf_counter()
        cfg = self.node_config
        try:
            adaptation: bool | dict[str, Any] = False
            if cfg.recovery and cfg.adaptation:
                # Real time: the work runs in a child process; with simulated time inline (the
                # lock-step plant waits), adopted after its modelled compute time.
                executor = "inline" if self.get_parameter("use_sim_time").value else "process"
                adaptation = {"executor": executor, **json.loads(cfg.adaptation_overrides or "{}"),
                              "enabled": True}
            startup: bool | dict[str, Any] = False
            if cfg.startup and cfg.recovery:         # it hands over to a braking controller
                from .startup import load_startup_config

                # Real time: the fit runs in a worker thread; simulated time: inline, adopted after
                # its modelled compute time (the lock-step plant waits).
                startup = {"enabled": load_startup_config(cfg.robot).enabled,
                           "executor": "inline" if self.get_parameter("use_sim_time").value else "process",
                           **json.loads(cfg.startup_overrides or "{}")}
            ctrl = build_controller(cfg.robot, cfg.mode, self.params, reference=(X, U, dt),
                                    nmpc=self.nmpc_config,
                                    recovery=json.loads(cfg.recovery_overrides or "{}") if cfg.recovery
                                    else False, adaptation=adaptation, startup=startup)
        except Exception as e:  # noqa: BLE001 - a bad reference must not kill the node
            self._refuse(f"controller construction failed: {type(e).__name__}: {e}")
            return
        self.controller = ctrl
        self._cmd_pub = self.create_publisher(JointState, topics.NMPC_COMMAND, qos.CONTROL)
        self.get_logger().info(f"controller ready in {time.perf_counter() - t0:.2f} s: "
                               f"{X.shape[1]} nodes of {dt * 1e3:.0f} ms, hold from node "
                               f"{self.controller.hold_start}")
        self.started = (self.torque_live if self.node_config.torque_live_topic
                        else bool(self.node_config.start_on_first_state))
        gc.collect()
        gc.freeze()
        gc.disable()

    def _on_start(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        if self.controller is None:
            response.success = False
            response.message = f"no controller: {self.refused or 'no reference yet'}"
        else:
            self.controller.reset()
            self.started = True
            response.success = True
            response.message = "reference clock starts on the next /state"
        return response

    def _on_torque_live(self, msg: Bool) -> None:
        live = bool(msg.data)
        if live and not self.torque_live:
            self.get_logger().info("torque live: the reference clock starts on the next /state")
            if self.controller is not None:
                self.controller.reset()
                self.started = True
        elif not live and self.torque_live:
            self.started = False
        self.torque_live = live

    # -------------------------------------------------------- control loop

    def _on_raw(self, msg: JointState) -> None:
        # Only while the startup records its excitation: afterwards nothing would use them.
        if not getattr(self.controller, "recording", False):
            return
        _, q, _, _ = joint_state_to_arrays(msg)
        if q is not None:
            if len(self._raw_q) >= _RAW_KEPT:
                self._raw_q.popitem(last=False)           # the oldest; one call: thread-safe
            self._raw_q[(msg.header.stamp.sec, msg.header.stamp.nanosec)] = q

    def _on_state(self, msg: JointState) -> None:
        ctrl = self.controller
        if ctrl is None:
            return                                  # no (or a refused) reference: publish nothing
        stamp = msg.header.stamp
        if not self.started:
            self._cmd_pub.publish(command_to_joint_state(stamp, (0.0, 0.0)))
            return
        t = time_to_seconds(stamp)
        t_start = time.perf_counter()
        try:
            _, q, dq, effort = joint_state_to_arrays(msg)
            x = np.concatenate([q, dq]) if q is not None and dq is not None else np.full(4, np.nan)
            observe = getattr(ctrl, "observe_torque", None)
            if observe is not None and effort is not None and np.all(np.isfinite(effort)):
                observe(t, effort)     # /state's effort: the torque over the step just ended
            q_raw = self._raw_q.pop((stamp.sec, stamp.nanosec), None)
            if q_raw is not None:
                ctrl.observe_position(t, q_raw)
            u, d = ctrl.feedback(t, x)
        except Exception as e:  # noqa: BLE001 - zero torque, keep the node alive
            self.errors += 1
            u, d = np.zeros(2), Diagnostics(Status.ERROR)
            self.get_logger().error(f"feedback failed at t = {t:.4f} s: {type(e).__name__}: {e}",
                                    throttle_duration_sec=1.0)
        fb = time.perf_counter() - t_start
        self._cmd_pub.publish(command_to_joint_state(stamp, u))
        self.updates += 1
        if d.status != Status.OK:
            self.failures += 1
        self._diag_pub.publish(diagnostics_to_msg({
            "state_stamp_s": t, "feedback_time_s": fb, "preparation_time_s": self._prep_time_s,
            "solve_time_s": fb + self._prep_time_s, "status": int(d.status),
            "qp_iterations": d.qp_iterations, "ref_index": d.ref_index,
            "cost": d.cost, "tau1_nm": u[0], "tau2_nm": u[1], "mode": float(d.mode.code)}))
        for tr in d.transitions:
            self._mode_pub.publish(String(data=json.dumps(tr)))
        if d.adaptation is not None:
            self._mode_pub.publish(String(data=json.dumps({"adaptation": d.adaptation}, default=float)))
            if d.adaptation.get("kind") == "startup":
                a = d.adaptation
                why = a.get("reason", f"residual {a.get('residual_nm', 0.0):.3g} N m")
                self.get_logger().info(f"startup identification at t = {t:.2f} s: "
                                       f"{'adopted the fit' if a.get('adopt') else 'kept the prior'}"
                                       f" ({why})")
        model = d.model_message(t)
        if model is not None:
            self._model_pub.publish(String(data=json.dumps(model)))
        t_prep = time.perf_counter()
        try:
            if d.status not in (Status.NAN_STATE, Status.ERROR):
                ctrl.prepare()
        except Exception as e:  # noqa: BLE001
            self.errors += 1
            self.get_logger().error(f"preparation failed at t = {t:.4f} s: {type(e).__name__}: {e}",
                                    throttle_duration_sec=1.0)
        self._prep_time_s = time.perf_counter() - t_prep
        if gc.get_count()[0] > GC_GEN0_THRESHOLD:
            gc.collect(0)

    def on_shutdown(self) -> None:
        """Called by ``run_nodes``: log the counters, give GC back."""
        self.get_logger().info(f"nmpc stopped: {self.updates} updates, {self.failures} failed, "
                               f"{self.errors} errors")
        if self.controller is not None:
            self.controller.close()
        if self._gc_was_enabled:
            gc.enable()


def main(args: list[str] | None = None) -> int:
    return run_nodes([NmpcNode], args)


if __name__ == "__main__":
    raise SystemExit(main())
