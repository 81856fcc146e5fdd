"""``dp-bringup replay BAG``: our estimator and NMPC, open loop, on a recorded run's samples.

The bag is a real run converted by ``dp-sysid import-npz`` (``ctrlrun_*.npz``) or any bag with
``/joint_states`` (position, hardware velocity, effort = the torque applied before the sample)
and ``/command``.  Every recorded sample goes through ``VelocityEstimator.update`` and the
controller's ``step``; our commands are *not* applied (the recorded controller drove the
pendulum), so this is a look at what our pipeline would have estimated and commanded beside
what the recorded one did, not a score.  The report gives our velocity error and the recorded
estimate's (``/recorded/state``, if present) against the zero-phase reference of
``dp_estimator.evaluation``, and the difference between our and the recorded commands.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dp_msgs_py import topics

RECORDED_STATE = "/recorded/state"   # dp_sysid.npz.RECORDED_STATE (kept in sync by a test)


class ReplayError(ValueError):
    """A bag is missing, unreadable or lacks what a replay needs."""


@dataclass
class ReplayInput:
    """Recorded samples: t (n,) s, q (n, 2) rad, dq_hw (n, 2) rad/s, effort (n, 2) N m (applied
    before each sample), command (n, 2) N m (latest at or before each sample), x_recorded (n, 4)
    or None, info (the bag's /sysid/info JSON)."""

    path: Path
    t: np.ndarray
    q: np.ndarray
    dq_hw: np.ndarray
    effort: np.ndarray
    command: np.ndarray
    x_recorded: np.ndarray | None
    info: dict[str, Any] = field(default_factory=dict)


def read_replay_input(bag: str | Path) -> ReplayInput:
    """The samples of ``bag`` (header stamps as time base)."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    bag = Path(bag)
    if not bag.exists():
        raise ReplayError(f"{bag}: bag not found")
    ts = get_typestore(Stores.ROS2_JAZZY)
    js: list[tuple[int, Any, Any, Any]] = []
    cmd: list[tuple[int, Any]] = []
    rec: dict[int, np.ndarray] = {}
    info: dict[str, Any] = {}
    try:
        with Reader(bag) as reader:
            conns = {c.topic: c for c in reader.connections}
            if topics.JOINT_STATES not in conns:
                raise ReplayError(f"{bag}: topic '{topics.JOINT_STATES}' is missing (bag has "
                                  f"{sorted(conns)})")
            use = [conns[k] for k in (topics.JOINT_STATES, topics.COMMAND, RECORDED_STATE,
                                      "/sysid/info") if k in conns]
            for conn, log_ns, raw in reader.messages(connections=use):
                msg = ts.deserialize_cdr(raw, conn.msgtype)
                if conn.topic == "/sysid/info":
                    info.update(json.loads(msg.data))
                    continue
                ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                ns = ns if ns > 0 else log_ns
                if conn.topic == topics.JOINT_STATES:
                    js.append((ns, msg.position, msg.velocity, msg.effort))
                elif conn.topic == topics.COMMAND:
                    cmd.append((ns, np.asarray(msg.effort, dtype=float)))
                else:
                    rec[ns] = np.concatenate([msg.position, msg.velocity])
    except ReplayError:
        raise
    except Exception as e:  # rosbags raises many types for corrupt / truncated storage
        raise ReplayError(f"{bag}: cannot read bag: {type(e).__name__}: {e}") from None
    if len(js) < 2:
        raise ReplayError(f"{bag}: topic '{topics.JOINT_STATES}' has {len(js)} messages, need 2")
    js.sort(key=lambda s: s[0])
    t_ns = np.array([s[0] for s in js], dtype=np.int64)
    for k, s in enumerate(js):
        if len(s[1]) != 2 or len(s[2]) != 2:
            raise ReplayError(f"{bag}: topic '{topics.JOINT_STATES}' message {k}: fields "
                              "'position' and 'velocity' need 2 entries (shoulder, elbow)")
    q = np.array([s[1] for s in js], dtype=float)
    dq = np.array([s[2] for s in js], dtype=float)
    eff = np.array([s[3] if len(s[3]) == 2 else (np.nan, np.nan) for s in js], dtype=float)
    command = np.zeros((len(js), 2))
    if cmd:
        cmd.sort(key=lambda c: c[0])
        c_ns = np.array([c[0] for c in cmd], dtype=np.int64)
        idx = np.searchsorted(c_ns, t_ns, side="right") - 1
        vals = np.array([c[1] for c in cmd])
        command[idx >= 0] = vals[idx[idx >= 0]]
    if np.isnan(eff).all():        # no effort recorded: the command before the sample
        eff = np.vstack([np.zeros((1, 2)), command[:-1]])
    x_rec = np.array([rec.get(int(n), np.full(4, np.nan)) for n in t_ns]) if rec else None
    return ReplayInput(bag, t_ns * 1e-9, q, dq, eff, command, x_rec, info)


@dataclass
class ReplayResult:
    inp: ReplayInput
    x_est: np.ndarray          # (n, 4) our estimate
    u: np.ndarray              # (n, 2) our controller's command
    status: np.ndarray         # (n,) solver status
    solve_time_s: np.ndarray   # (n,)
    dq_ref: np.ndarray         # (n, 2) zero-phase reference velocity
    robot: str
    mode: list[str] = field(default_factory=list)   # (n,) the controller's mode per sample


def replay(inp: ReplayInput, robot: str | None = None, params: Any = None,
           estimator_config: Any = None, progress: bool = False,
           recovery: bool = False) -> ReplayResult:
    """Run the estimator and the NMPC (``RtiController`` on the shipped compliant reference,
    time-indexed from the first sample; ``recovery``: inside the recovery wrapper, which
    brakes when the state is far from that reference) open loop."""
    import dp_model
    from dp_estimator import EstimatorConfig, VelocityEstimator
    from dp_estimator.evaluation import reference_velocity
    from dp_nmpc.factory import build_controller

    robot = robot or str(inp.info.get("plant") or "pendubot")
    params = params or dp_model.load_shipped()
    est = VelocityEstimator(estimator_config or EstimatorConfig())
    # A replay feeds recorded states: no excitation of its own before them.
    ctrl = build_controller(robot, "compliant", params, recovery=recovery, startup=False)
    n = inp.t.size
    x_est, u = np.zeros((n, 4)), np.zeros((n, 2))
    status, solve = np.zeros(n, dtype=int), np.zeros(n)
    modes: list[str] = []
    t0 = float(inp.t[0])
    wall = time.perf_counter()
    for k in range(n):
        q, dq = est.update(float(inp.t[k]), inp.q[k], inp.dq_hw[k], inp.effort[k])
        x_est[k, :2], x_est[k, 2:] = q, dq
        u[k], d = ctrl.step(float(inp.t[k]) - t0, x_est[k])
        status[k] = int(d.status)
        solve[k] = d.solve_time_s
        modes.append(str(d.mode))
        if progress and k % 1000 == 0:
            print(f"[replay] {k}/{n} samples, {time.perf_counter() - wall:.0f} s", file=sys.stderr)
    return ReplayResult(inp, x_est, u, status, solve, reference_velocity(inp.t, inp.q), robot, modes)


def _p95(a: np.ndarray) -> float:
    a = np.abs(a[np.isfinite(a)])
    return float(np.percentile(a, 95)) if a.size else float("nan")


def replay_report(r: ReplayResult, skip: int = 10) -> dict[str, Any]:
    """Velocity error p95 (pooled joints; all samples and |dq_ref| > 10 rad/s) of the hardware
    velocity, our estimate and the recorded estimate; our vs the recorded commands."""
    sl = slice(skip, -skip)
    ref = r.dq_ref[sl]
    fast = np.abs(ref) > 10.0
    rows = {"raw_hardware": r.inp.dq_hw[sl], "ours": r.x_est[sl, 2:]}
    if r.inp.x_recorded is not None:
        rows["recorded_estimate"] = r.inp.x_recorded[sl, 2:]
    vel = {k: {"p95_rad_s": _p95(v - ref), "fast_p95_rad_s": _p95((v - ref)[fast])}
           for k, v in rows.items()}
    du = r.u - r.inp.command
    from dp_model.robots import get_robot

    return {
        "bag": str(r.inp.path), "robot": r.robot, "samples": int(r.inp.t.size),
        "duration_s": float(r.inp.t[-1] - r.inp.t[0]),
        "effort_convention": r.inp.info.get("effort", "effort as recorded"),
        "velocity_error_vs_zero_phase_reference": vel,
        "fast_samples": int(fast.sum()),
        "command_rms_difference_N_m": [float(np.sqrt(np.mean(du[:, j] ** 2))) for j in range(2)],
        "command_max_abs_ours_N_m": [float(np.abs(r.u[:, j]).max()) for j in range(2)],
        "command_max_abs_recorded_N_m": [float(np.abs(r.inp.command[:, j]).max()) for j in range(2)],
        "actuated_joint": int(get_robot(r.robot).active),
        "failed_solves": int((r.status != 0).sum()),
        "mode_share": {m: r.mode.count(m) / max(len(r.mode), 1) for m in sorted(set(r.mode))},
        "solve_time_p50_ms": float(np.nanmedian(r.solve_time_s) * 1e3),
        "note": "open loop: the recorded controller drove the pendulum; a look, not a score",
    }


def format_replay_report(rep: dict[str, Any]) -> str:
    lines = [f"replay of {rep['bag']} ({rep['robot']}, {rep['samples']} samples, "
             f"{rep['duration_s']:.2f} s), {rep['note']}",
             f"effort: {rep['effort_convention']}",
             f"velocity error p95 vs zero-phase reference (rad/s; fast: |dq| > 10 rad/s, "
             f"{rep['fast_samples']} samples):"]
    for k, v in rep["velocity_error_vs_zero_phase_reference"].items():
        lines.append(f"  {k:18s} {v['p95_rad_s']:6.3f}   fast {v['fast_p95_rad_s']:6.3f}")
    lines.append("command RMS (ours - recorded), N m: "
                 + ", ".join(f"{x:.4f}" for x in rep["command_rms_difference_N_m"]))
    lines.append("command max |u| ours / recorded, N m: "
                 + ", ".join(f"{a:.4f}/{b:.4f}" for a, b in zip(rep["command_max_abs_ours_N_m"],
                                                                 rep["command_max_abs_recorded_N_m"],
                                                                 strict=True)))
    lines.append(f"failed solves {rep['failed_solves']}, controller time p50 "
                 f"{rep['solve_time_p50_ms']:.2f} ms, modes "
                 + ", ".join(f"{m} {100 * f:.0f} %" for m, f in rep["mode_share"].items()))
    return "\n".join(lines)


def plot_replay(r: ReplayResult, path: str | Path) -> Path:
    """Angles, velocities (hardware, recorded estimate, ours, reference) and commands."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    t = r.inp.t - r.inp.t[0]
    fig, ax = plt.subplots(3, 2, figsize=(13, 9), sharex=True)
    for j, name in enumerate(("shoulder", "elbow")):
        ax[0, j].plot(t, r.inp.q[:, j], "k", lw=0.8, label="recorded q")
        ax[0, j].plot(t, r.x_est[:, j], "tab:blue", lw=0.8, ls="--", label="our q")
        ax[0, j].set(title=f"{name} angle (rad)")
        ax[1, j].plot(t, r.inp.dq_hw[:, j], color="0.6", lw=0.6, label="hardware")
        if r.inp.x_recorded is not None:
            ax[1, j].plot(t, r.inp.x_recorded[:, 2 + j], "tab:orange", lw=0.7, label="recorded estimate")
        ax[1, j].plot(t, r.x_est[:, 2 + j], "tab:blue", lw=0.7, label="ours")
        ax[1, j].plot(t, r.dq_ref[:, j], "k", lw=0.6, ls=":", label="zero-phase reference")
        ax[1, j].set(title=f"{name} velocity (rad/s)")
        ax[2, j].plot(t, r.inp.command[:, j], "tab:orange", lw=0.7, label="recorded command")
        ax[2, j].plot(t, r.u[:, j], "tab:blue", lw=0.7, label="our NMPC (open loop)")
        ax[2, j].set(title=f"{name} torque (N m)", xlabel="t (s)")
    for a in ax[:, 0]:
        a.legend(fontsize=7, loc="upper left")
    fig.suptitle(f"replay of {r.inp.path.name}: our estimator and NMPC beside the recorded run")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def add_parser(sub: Any) -> None:
    p = sub.add_parser("replay", help="estimator + NMPC open loop on a recorded bag: report, figure")
    p.add_argument("bag")
    p.add_argument("-o", "--output", default="", help="folder for replay.txt/.json/.png "
                   "(default: <bag>_replay)")
    p.add_argument("--robot", default="", help="acrobot|pendubot (default: the bag's 'plant')")
    p.add_argument("--params", default="", help="controller model YAML or shipped name")
    p.add_argument("--recovery", action="store_true", help="the NMPC inside its recovery wrapper")
    p.add_argument("--no-plot", action="store_true")


def replay_main(a: argparse.Namespace) -> int:
    import dp_model

    try:
        inp = read_replay_input(a.bag)
    except ReplayError as e:
        print(f"dp-bringup replay: {e}", file=sys.stderr)
        return 1
    params = None
    if a.params:
        is_file = Path(a.params).is_file()
        params = dp_model.load_params(a.params) if is_file else dp_model.load_shipped(a.params)
    res = replay(inp, a.robot or None, params, progress=True, recovery=a.recovery)
    out = Path(a.output or f"{Path(a.bag).resolve()}_replay")
    out.mkdir(parents=True, exist_ok=True)
    rep = replay_report(res)
    text = format_replay_report(rep)
    (out / "replay.txt").write_text(text + "\n")
    (out / "replay.json").write_text(json.dumps(rep, indent=2, sort_keys=True) + "\n")
    print(text)
    print(f"report: {out / 'replay.txt'}")
    if not a.no_plot:
        print(f"figure: {plot_replay(res, out / 'replay.png')}")
    return 0
