"""Run report from a bag: the spec's Table IV (and Table V for disturbance runs), no rclpy.

Definitions (all from the bag's raw messages):

* loop steps: NMPC updates (``/nmpc/diagnostics`` messages); aborted: a platform safety exception
  (``/plant/events`` kind ``exception``) or a supervisor trip (``/safety/status`` state tripped).
* final |q1 - pi|, |q2|: last ``/joint_states`` sample (measured, wrapped differences).
* peak |dq|: filtered (``/state``) and raw hardware velocity (``/joint_states``).
* peak main / passive sent command: max |effort| of ``/command`` on the driven / passive joint.
* failed solves: ``/nmpc/diagnostics`` status != 0.
* 1-step prediction error p95: RK4 (``dp_model.rk4_step``, the controller's parameters) from each
  measured sample (wrapped q, hardware dq) over the measured step with the applied torque (the
  next sample's measured effort; the latest earlier ``/command`` if the plant reports none) vs
  the next sample; absolute errors pooled over both joints, angle errors wrapped. Steps longer
  than 3 nominal periods (gaps) are left out.
* solve time: ``solve_time_s`` of the diagnostics (preparation + feedback, one RTI iteration).
* loop period: differences of the sample stamps; wall period: of their receive times.
* latency: receive time of the ``/command`` answering a sample minus the sample's receive time.
* first arrival upright: first sample after the NMPC started with |q1 - pi| < 0.2 and |q2| < 0.2
  (measured, wrapped), in s after the NMPC's first update.
* recovery after a disturbance: time from it until the pendulum enters that box and stays there
  until the next disturbance or the end of the run.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

import dp_model
from dp_hardware_bridge import disturbances
from dp_model.robots import CONTROL_PERIOD_S, get_robot

from .bagdata import RunData, read_run

UPRIGHT_BOX_RAD = 0.2


def _stats_ms(x: np.ndarray) -> dict[str, float]:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"mean_ms": math.nan, "sd_ms": math.nan, "p50_ms": math.nan, "p99_ms": math.nan,
                "max_ms": math.nan, "n": 0}
    return {"mean_ms": float(x.mean() * 1e3), "sd_ms": float(x.std() * 1e3),
            "p50_ms": float(np.percentile(x, 50) * 1e3), "p99_ms": float(np.percentile(x, 99) * 1e3),
            "max_ms": float(x.max() * 1e3), "n": int(x.size)}


def upright_mask(q: np.ndarray, box: float = UPRIGHT_BOX_RAD) -> np.ndarray:
    wrap = dp_model.wrap_angle
    return (np.abs(wrap(q[:, 0] - math.pi)) < box) & (np.abs(wrap(q[:, 1])) < box)


def one_step_errors(run: RunData, params: dp_model.BaseParams, nominal_period_s: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Pooled absolute 1-step errors (angle rad, velocity rad/s), each (2 * steps,)."""
    js = run.joint_states
    if len(js) < 2:
        return np.zeros(0), np.zeros(0)
    dt = np.diff(js.t)
    ok = (dt > 0) & (dt < 3 * nominal_period_s)
    tau = js.effort[1:].copy()
    missing = ~np.isfinite(tau).all(axis=1)
    if missing.any():
        cmd = run.command
        tau_cmd = np.zeros((len(js) - 1, 2))
        if len(cmd):
            idx = np.searchsorted(cmd.t, js.t[:-1], side="left") - 1
            has = idx >= 0
            tau_cmd[has] = cmd.effort[idx[has]]
        tau[missing] = tau_cmd[missing]
    x = np.concatenate([js.position[:-1], js.velocity[:-1]], axis=1)[ok]
    if x.shape[0] == 0:
        return np.zeros(0), np.zeros(0)
    pred = np.atleast_2d(dp_model.rk4_step(x, tau[ok], dt[ok], params))
    e_q = np.abs(dp_model.wrap_angle(pred[:, :2] - js.position[1:][ok])).ravel()
    e_dq = np.abs(pred[:, 2:] - js.velocity[1:][ok]).ravel()
    return e_q, e_dq


def compute_report(run: RunData, params: dp_model.BaseParams | None = None) -> dict[str, Any]:
    """Every number of the report as a JSON-ready dict."""
    meta = run.meta or {}
    info = run.reference_info or {}
    robot_name = meta.get("robot") or info.get("robot") or "pendubot"
    robot = get_robot(robot_name)
    a, p = robot.active, robot.passive
    names = ("shoulder", "elbow")
    params = params or dp_model.load_params(meta.get("params_file") or dp_model.shipped_params_path())
    rate = float(meta.get("rate_hz") or 1.0 / CONTROL_PERIOD_S)
    period = 1.0 / rate
    js, st, cmd, nc = run.joint_states, run.state, run.command, run.nmpc_command
    diag = run.diagnostics
    status = diag.get("status", np.zeros(0))
    steps = int(status.size)
    failed = int(np.sum(status != 0))
    exceptions = [e for e in run.events if e.get("kind") == "exception"]
    trips = [s for s in run.safety if s.get("state") == "tripped"]
    aborted = bool(exceptions or trips)
    rep: dict[str, Any] = {
        "bag": str(run.path), "robot": robot_name, "mode": meta.get("mode") or info.get("mode"),
        "run": {k: meta.get(k) for k in ("lockstep", "in_process", "rate_hz", "duration_s",
                                         "disturbance_presets", "seed") if k in meta},
        "params_sha256": params.sha256(),
        "reference_params_sha256": info.get("params_sha256"),
        "samples": len(js), "loop_steps": steps,
        "aborted": aborted,
        "abort_reason": (exceptions[0].get("message") if exceptions
                         else (trips[0].get("trip_reason") if trips else None)),
        "supervisor_tripped": bool(trips),
        "supervisor_states": sorted({s.get("state") for s in run.safety}),
        "failed_solves": failed,
    }
    if len(js):
        q_end = js.position[-1]
        rep["final_abs_q1_minus_pi_rad"] = float(abs(dp_model.wrap_angle(q_end[0] - math.pi)))
        rep["final_abs_q2_rad"] = float(abs(dp_model.wrap_angle(q_end[1])))
        rep["peak_abs_dq_raw_rad_s"] = float(np.nanmax(np.abs(js.velocity)))
    if len(st):
        rep["peak_abs_dq_filtered_rad_s"] = float(np.nanmax(np.abs(st.velocity)))
    if len(cmd):
        rep["peak_main_sent_nm"] = float(np.nanmax(np.abs(cmd.effort[:, a])))
        rep["peak_passive_sent_nm"] = float(np.nanmax(np.abs(cmd.effort[:, p])))
        rep["last_command_nm"] = cmd.effort[np.argmax(cmd.log)].tolist()
    if len(nc):
        rep["peak_main_nmpc_nm"] = float(np.nanmax(np.abs(nc.effort[:, a])))
    rep["main_joint"], rep["passive_joint"] = names[a], names[p]
    e_q, e_dq = one_step_errors(run, params, period)
    rep["one_step_q_p95_rad"] = float(np.percentile(e_q, 95)) if e_q.size else math.nan
    rep["one_step_q_median_rad"] = float(np.percentile(e_q, 50)) if e_q.size else math.nan
    rep["one_step_dq_p95_rad_s"] = float(np.percentile(e_dq, 95)) if e_dq.size else math.nan
    rep["one_step_transitions"] = int(e_q.size // 2)
    rep["solve_time"] = _stats_ms(diag.get("solve_time_s", np.zeros(0)))
    rep["feedback_time"] = _stats_ms(diag.get("feedback_time_s", np.zeros(0)))
    rep["loop_period"] = _stats_ms(np.diff(js.t)) if len(js) > 1 else _stats_ms(np.zeros(0))
    # wall clock from sample 1 on (sample 0 waits for the controller's start-up)
    rep["wall_period"] = _stats_ms(np.diff(js.log[1:])) if len(js) > 2 else _stats_ms(np.zeros(0))
    if len(js) > 2 and js.log[-1] > js.log[1]:
        rep["achieved_rate_hz"] = float((len(js) - 2) / (js.log[-1] - js.log[1]))
    rep["latency"] = _stats_ms(_latencies(run))
    missed = [e for e in run.events if e.get("kind") == "missed_deadline"]
    ends = [e for e in run.events if e.get("kind") in ("end", "shutdown")]
    rep["missed_deadlines"] = int(max([len(missed)] + [int(e.get("missed_deadlines", 0)) for e in ends]))
    # time to first arrival upright, from the NMPC's first update
    t_start = float(diag["state_stamp_s"][0]) if steps and "state_stamp_s" in diag else (
        float(js.t[0]) if len(js) else 0.0)
    rep["nmpc_start_s"] = t_start
    rep["first_upright_s"] = None
    if len(js):
        up = upright_mask(js.position) & (js.t >= t_start)
        if up.any():
            rep["first_upright_s"] = float(js.t[np.argmax(up)] - t_start)
    rep["disturbances"] = _disturbances(run, t_start)
    return rep


def _latencies(run: RunData) -> np.ndarray:
    js, cmd = run.joint_states, run.command
    if not len(js) or not len(cmd):
        return np.zeros(0)
    ns_js = np.round(js.t * 1e9).astype(np.int64)
    ns_cmd = np.round(cmd.t * 1e9).astype(np.int64)
    order = np.argsort(cmd.log, kind="stable")
    first: dict[int, float] = {}
    for i in order:                     # first /command that answers each sample
        first.setdefault(int(ns_cmd[i]), float(cmd.log[i]))
    # from the last copy of a republished (lock-step start-up) sample
    lat = [first[int(n)] - lg for n, lg in zip(ns_js, js.log_last, strict=False) if int(n) in first]
    return np.array(lat)


def _disturbances(run: RunData, t_start: float) -> list[dict[str, Any]]:
    js = run.joint_states
    evs = [e for e in run.events if disturbances.is_disturbance_event(e)]
    out: list[dict[str, Any]] = []
    up = upright_mask(js.position) if len(js) else np.zeros(0, dtype=bool)
    times = [float(e.get("t_applied", e.get("t", 0.0))) for e in evs]
    for i, e in enumerate(evs):
        t0 = times[i]
        t_end = times[i + 1] if i + 1 < len(evs) else math.inf
        seg = (js.t >= t0) & (js.t < t_end)
        rec = None
        if seg.any():
            idx = np.flatnonzero(seg)
            ok = up[idx]
            if ok[-1]:
                # last entry into the box that lasts to the end of the segment
                bad = np.flatnonzero(~ok)
                first_good = idx[bad[-1] + 1] if bad.size else idx[0]
                rec = float(js.t[first_good] - t0)
        fields = disturbances.kind_class(e["type"]).field_names()[1:]      # all but t
        out.append({"type": e.get("type"), "t_s": t0, "recovered": rec is not None,
                    "recovery_s": rec, **{k: e[k] for k in fields if k in e}})
    return out


def _f(x: Any, fmt: str = "{:.4g}") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return fmt.format(x)


def _pm(x: dict[str, float]) -> str:
    return f"{_f(x['mean_ms'], '{:.3f}')} +- {_f(x['sd_ms'], '{:.3f}')}"


def format_report(rep: dict[str, Any]) -> str:
    """Plain-text tables: Table IV rows for this run, then the disturbance rows (Table V)."""
    s, fb, lp, wp, lat = (rep["solve_time"], rep["feedback_time"], rep["loop_period"],
                          rep["wall_period"], rep["latency"])
    steps = rep["loop_steps"]
    run = rep.get("run", {})
    mode = "lock-step" if run.get("lockstep", True) else "real-time"
    rows = [
        ("Loop steps / aborted",
         f"{steps} / {'yes: ' + str(rep['abort_reason']) if rep['aborted'] else 'no'}"),
        ("Final |q1 - pi| (rad, wrapped)", _f(rep.get("final_abs_q1_minus_pi_rad"), "{:.5f}")),
        ("Final |q2| (rad, wrapped)", _f(rep.get("final_abs_q2_rad"), "{:.5f}")),
        ("Peak |dq| filtered / raw (rad/s)", f"{_f(rep.get('peak_abs_dq_filtered_rad_s'), '{:.1f}')} / "
                                             f"{_f(rep.get('peak_abs_dq_raw_rad_s'), '{:.1f}')}"),
        ("Main sent command (N m)", f"{_f(rep.get('peak_main_sent_nm'), '{:.3f}')} ({rep['main_joint']})"),
        ("Passive sent command (N m)",
         f"{_f(rep.get('peak_passive_sent_nm'), '{:.3f}')} ({rep['passive_joint']})"),
        ("Failed solves", f"{rep['failed_solves']}/{steps}"),
        ("1-step q err p95 (rad)", _f(rep["one_step_q_p95_rad"], "{:.5f}")),
        ("1-step dq err p95 (rad/s)", _f(rep["one_step_dq_p95_rad_s"], "{:.3f}")),
        ("Solve mean +- SD / p99 (ms)", f"{_f(s['mean_ms'], '{:.3f}')} +- {_f(s['sd_ms'], '{:.3f}')} / "
                                        f"{_f(s['p99_ms'], '{:.3f}')}"),
        ("  feedback phase p50 / p99 (ms)", f"{_f(fb['p50_ms'], '{:.3f}')} / {_f(fb['p99_ms'], '{:.3f}')}"),
        (f"Loop period mean +- SD (ms, {mode} stamps)", _pm(lp)),
        ("Wall period mean +- SD (ms, receive times)", _pm(wp)),
        ("Meas.-to-command latency p50 / p99 (ms)",
         f"{_f(lat['p50_ms'], '{:.3f}')} / {_f(lat['p99_ms'], '{:.3f}')}"),
        ("Missed deadlines", str(rep["missed_deadlines"])),
        ("Supervisor tripped", "yes" if rep["supervisor_tripped"] else "no"),
        ("First arrival upright (s, |q1-pi|,|q2| < 0.2 wrapped)", _f(rep.get("first_upright_s"), "{:.2f}")),
    ]
    w = max(len(r[0]) for r in rows)
    head = f"Run report: {rep['robot']} {rep.get('mode')} ({mode}) - {rep['bag']}"
    lines = [head, "-" * len(head)] + [f"{k:<{w}}  {v}" for k, v in rows]
    if rep.get("reference_params_sha256") and rep["reference_params_sha256"] != rep["params_sha256"]:
        lines.append("WARNING: the reference was computed for other parameters than the report's model")
    if rep["disturbances"]:
        lines += ["", "Disturbances (Table V; errors above cover the full run):"]
        for d in rep["disturbances"]:
            cls = disturbances.REGISTRY.get(d["type"])
            what = cls.describe(d) if cls else str(d["type"])
            rec = f"recovered after {d['recovery_s']:.2f} s" if d["recovered"] else "NOT recovered"
            lines.append(f"  t = {d['t_s']:.3f} s  {what}: {rec}")
    return "\n".join(lines)


def report_bag(bag: str | Path, params_file: str | None = None, progress: bool = True) -> dict[str, Any]:
    run = read_run(bag, progress=progress)
    params = dp_model.load_params(params_file) if params_file else None
    return compute_report(run, params)


def write_report_files(bag: str | Path, out_dir: str | Path, plot: bool = True,
                       params_file: str | None = None, provenance: dict[str, Any] | None = None
                       ) -> dict[str, Path]:
    """report.txt, report.json (and figure.png) next to the bag; ``provenance`` ({git_commit,
    config_sha256, seed}) goes into both."""
    out_dir = Path(out_dir)
    run = read_run(bag, progress=True)
    rep = compute_report(run, dp_model.load_params(params_file) if params_file else None)
    text = format_report(rep)
    if provenance is not None:
        rep["provenance"] = provenance
        text += (f"\ncommit {provenance['git_commit']}, config sha256 {provenance['config_sha256'][:16]}, "
                 f"seed {provenance['seed']}")
    paths = {"report_txt": out_dir / "report.txt", "report_json": out_dir / "report.json"}
    paths["report_txt"].write_text(text + "\n")
    paths["report_json"].write_text(json.dumps(rep, indent=2, sort_keys=True, default=str) + "\n")
    if plot:
        from .figure import plot_run

        paths["figure"] = plot_run(run, out_dir / "figure.png", rep)
    return paths
