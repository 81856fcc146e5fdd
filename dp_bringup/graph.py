"""The node graph of a simulated run, as a launch file would describe it (no rclpy at import).

``SimOptions`` is what ``dp-bringup sim`` parses; ``node_specs`` turns it into one ``NodeSpec``
per node (name, console script, parameters) in start order; the in-process and the
multi-process runners both start exactly these.

Disturbance presets (``--disturbance``, spec "Disturbance Tests"; the shorthands of the kinds in
``dp_hardware_bridge.disturbances``):

``jump@T``   position jump to [pi - 0.25, 0.25] rad at T s, velocities set to 0 (the spec gives
             positions only);
``pulse@T``  a 0.1-s, 15 mN m torque pulse on the passive joint (the elbow of the pendubot, the
             shoulder of the acrobot) from T s; bare pulses alternate in sign in the order given
             (+, -, +, ...), so ``pulse@7 pulse@9`` is the spec's +15 / -15 mN m pair;
``pulse@T:MNM`` the same with an explicit signed torque in mN m;
``pulses``   = ``pulse@7 pulse@9``; ``jump`` = ``jump@5``;
a JSON object (any kind) is checked and passed through as one ``disturbances`` entry of the plant.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dp_hardware_bridge import disturbances
from dp_model.robots import ASSIST_LIMIT_NM, CONTROL_PERIOD_S
from dp_msgs_py import topics

#: Node names, in start order.
NODE_ORDER = ("sim_plant", "estimator", "safety_supervisor", "reference_server", "nmpc")
EXECUTABLES = {"sim_plant": "dp-sim-plant", "estimator": "dp-estimator",
               "safety_supervisor": "dp-safety-supervisor", "reference_server": "dp-reference-server",
               "nmpc": "dp-nmpc", "recorder": "dp-record"}


def parse_disturbances(items: Sequence[str], robot: str) -> list[dict[str, Any]]:
    """Preset strings (module docstring) -> the plant's ``disturbances`` list."""
    return disturbances.parse_shorthand(items, robot)


@dataclass
class SimOptions:
    """One simulated run (``dp-bringup sim``)."""

    robot: str = "pendubot"
    mode: str = "compliant"
    duration_s: float = 0.0            # 0: reference length + 1 s (later disturbances: + 3 s)
    params_file: str = ""              # controller (estimator, reference, NMPC) model
    plant_params_file: str = ""        # plant model ("" = the controller's)
    reference_file: str = ""           # "" = the shipped reference of robot/mode
    disturbances: list[str] = field(default_factory=list)
    lockstep: bool = True
    rate_hz: float = 1.0 / CONTROL_PERIOD_S
    in_process: bool = True
    bag_dir: Path | None = None
    record: bool = True
    domain_id: int | None = None
    seed: int = 0
    lockstep_timeout_s: float = 0.5
    plant_overrides: dict[str, Any] = field(default_factory=dict)
    nmpc_overrides: dict[str, Any] = field(default_factory=dict)
    hardware: bool = False             # the CloudPendulum bridge in place of the sim plant
    cell_id: int = 203
    bridge_overrides: dict[str, Any] = field(default_factory=dict)
    recovery: bool = True              # NMPC recovery state machine (dp_nmpc.recovery)
    adapt: bool = False                # with recovery: online identification + re-planning (dp_nmpc.adaptive)
    startup: bool = True               # with recovery: identify the cell first as the robot file says
    realtime_priority: int = 0         # real-time runs: SCHED_FIFO priority of the control path; 0 = normal
    composed: bool = False             # hardware: one process answers each sample in its loop thread
    extra_env: dict[str, str] = field(default_factory=dict)   # for the node processes (fake client options)

    @property
    def effective_realtime_priority(self) -> int:
        """``realtime_priority`` in a real-time run; 0 in lock-step (simulated time needs none)."""
        return 0 if self.lockstep else int(self.realtime_priority)

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    def disturbance_list(self) -> list[dict[str, Any]]:
        return parse_disturbances(self.disturbances, self.robot)

    def resolved_duration_s(self) -> float:
        """``duration_s`` or the reference length + 1 s (+ the excitation and 2 s to brake with the
        identification before the swing-up), and after the last disturbance 3 s (with recovery
        10 s: room to brake, swing up again and settle in the hold)."""
        if self.duration_s > 0:
            return self.duration_s
        from dp_reference.reference_file import load_reference, shipped_reference_path

        path = self.reference_file or shipped_reference_path(self.robot, self.mode)
        d = load_reference(path).duration_s + 1.0
        if self.recovery and self.startup:
            from dp_nmpc.startup import load_startup_config

            st = load_startup_config(self.robot)
            d += (st.excitation_s + 2.0) if st.enabled else 0.0     # excite, fit, brake to rest
        dist = self.disturbance_list()
        if dist:
            after = 10.0 if self.recovery else 3.0
            d = max(d, max(disturbances.from_dict(x).end_s for x in dist) + after)
        return d

    def summary(self) -> dict[str, Any]:
        return {"robot": self.robot, "mode": self.mode, "duration_s": self.resolved_duration_s(),
                "params_file": self.params_file, "plant_params_file": self.plant_params_file,
                "reference_file": self.reference_file, "disturbances": self.disturbance_list(),
                "disturbance_presets": list(self.disturbances), "lockstep": self.lockstep,
                "rate_hz": self.rate_hz, "in_process": self.in_process, "seed": self.seed,
                "realtime_priority": self.effective_realtime_priority,
                **({"composed": self.composed} if self.hardware else {})}


@dataclass
class NodeSpec:
    """One node: its name, its console script and its ROS parameters."""

    name: str
    executable: str
    params: dict[str, Any]
    module: str = ""                   # started as ``python -m module`` instead of ``executable``

    def factory(self):
        """The node class (imported lazily: rclpy only when a runner needs it)."""
        if self.name == "sim_plant":
            from dp_hardware_bridge.sim_node import SimPlantNode as cls
        elif self.name == "estimator":
            from dp_estimator.node import EstimatorNode as cls
        elif self.name == "safety_supervisor":
            from dp_hardware_bridge.supervisor_node import SupervisorNode as cls
        elif self.name == "reference_server":
            from dp_reference.node import ReferenceServer as cls
        elif self.name == "nmpc":
            from dp_nmpc.node import NmpcNode as cls
        elif self.name == "cloudpendulum_bridge" and self.module:
            from .composed_node import ComposedBridgeNode as cls
        elif self.name == "cloudpendulum_bridge":
            from dp_hardware_bridge.cloudpendulum_node import CloudPendulumBridgeNode as cls
        else:
            raise KeyError(self.name)
        return cls

    def ros_args(self) -> list[str]:
        """``--ros-args -r __node:=name -p k:=v ...`` (values as YAML, as ``ros2 run`` takes them)."""
        args = ["--ros-args", "-r", f"__node:={self.name}"]
        for k, v in self.params.items():
            args += ["-p", f"{k}:={yaml_value(v)}"]
        return args


def yaml_value(v: Any) -> str:
    """A parameter value in the YAML form ``-p name:=value`` parses back to the same type."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return "'" + v.replace("'", "''") + "'"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(yaml_value(x) for x in v) + "]"
    raise TypeError(f"parameter value {v!r} has no YAML form")


def node_specs(opts: SimOptions) -> list[NodeSpec]:
    """The graph of ``opts`` in start order (plant first, NMPC last)."""
    sim_time = {"use_sim_time": True} if opts.lockstep else {}
    assisted = opts.mode == "assisted"
    plant = {"robot": opts.robot, "period_s": opts.period_s, "lockstep": opts.lockstep,
             "duration_s": opts.resolved_duration_s(), "seed": int(opts.seed),
             "params_file": opts.plant_params_file or opts.params_file,
             "passive_assist_nm": ASSIST_LIMIT_NM if assisted else 0.0,
             "disturbances": json.dumps(opts.disturbance_list()),
             "lockstep_timeout_s": opts.lockstep_timeout_s,
             "realtime_priority": opts.effective_realtime_priority,
             **opts.plant_overrides}
    estimator = {**sim_time}
    if opts.params_file:
        estimator["params_file"] = opts.params_file
    supervisor = {"robot": opts.robot, "control_period_s": opts.period_s,
                  "allow_passive_assist": assisted, **sim_time}
    reference = {"robot": opts.robot, "mode": opts.mode, "reference_file": opts.reference_file,
                 "params_file": opts.params_file, **sim_time}
    nmpc = {"robot": opts.robot, "mode": opts.mode, "params_file": opts.params_file,
            "control_period_s": opts.period_s, "recovery": bool(opts.recovery),
            "adaptation": bool(opts.recovery and opts.adapt), "startup": bool(opts.startup), **sim_time}
    if opts.nmpc_overrides:
        nmpc["config_overrides"] = json.dumps(opts.nmpc_overrides)
    params = {"sim_plant": plant, "estimator": estimator, "safety_supervisor": supervisor,
              "reference_server": reference, "nmpc": nmpc}
    specs = [NodeSpec(n, EXECUTABLES[n], params[n]) for n in NODE_ORDER]
    if opts.hardware:
        # Real cell: real time, no /clock; the bridge books the cell and owns the torque path.
        bridge = {"experiment_type": opts.robot.capitalize(), "cell_id": int(opts.cell_id),
                  "experiment_time_s": opts.resolved_duration_s(), "record": True,
                  "control_period_s": opts.period_s,
                  "realtime_priority": opts.effective_realtime_priority,
                  "require_publishers": ["/command", "/nmpc/command"],
                  "require_subscribers": ["/joint_states", "/state"], **opts.bridge_overrides}
        if opts.composed:
            # One process: the bridge's loop thread answers each sample itself (composed_node).
            bridge.update({"require_publishers": [],
                           # the recorder's own topics (the bring-up monitor listens to /joint_states)
                           "require_subscribers": ([topics.JOINT_STATES, topics.STATE, topics.COMMAND,
                                                    topics.NMPC_DIAGNOSTICS] if opts.record else []),
                           "chain.robot": opts.robot, "chain.mode": opts.mode,
                           "chain.params_file": opts.params_file,
                           "chain.reference_file": opts.reference_file,
                           "chain.recovery": bool(opts.recovery),
                           "chain.adaptation": bool(opts.recovery and opts.adapt),
                           "chain.startup": bool(opts.startup),
                           **opts.bridge_overrides})
            if opts.nmpc_overrides:
                bridge["chain.nmpc_overrides"] = json.dumps(opts.nmpc_overrides)
            return [NodeSpec("cloudpendulum_bridge", "", bridge, module="dp_bringup.composed_node")]
        specs[0] = NodeSpec("cloudpendulum_bridge", "dp-cloudpendulum-bridge", bridge)
        # The reference clock starts only once the bridge forwards torque (after its warm-up).
        specs[-1].params["torque_live_topic"] = topics.TORQUE_LIVE
    return specs


def params_yaml(specs: Sequence[NodeSpec]) -> str:
    """All parameters as one ROS params file (saved with each run)."""
    import yaml

    return yaml.safe_dump({s.name: {"ros__parameters": dict(s.params)} for s in specs}, sort_keys=False)


def default_domain_id() -> int:
    """A ROS_DOMAIN_ID unlikely to be shared with a parallel run: 1..100 from the pid."""
    return 1 + os.getpid() % 100
