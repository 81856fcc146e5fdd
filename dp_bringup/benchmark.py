"""Organizer-style disturbance benchmark in simulation (``dp-bringup benchmark``).

Each trial: one simulated cell (``protocols/cells.yaml``: plant model, sensor noise, latency)
under a disturbance protocol (``protocols/<name>.yaml``), controlled by the NMPC with
recovery (``dp_nmpc.recovery.RecoveringController``, shipped cell-203 model and reference).
Trials run lock-step without ROS (``dp_bringup.closed_loop.run_closed_loop``: SimPlant ->
VelocityEstimator -> controller, the library pieces the nodes run) in worker processes.

Score (uptime): the time during which the *measured* positions satisfy wrapped
|q1 - pi| < 0.2 rad and |q2| < 0.2 rad; each sample counts for the time until the next sample.
A platform exception (|dq| > 50 rad/s, |tau| > 0.15 N m) ends the trial; its score is the
uptime until then.  Recovery time after a reset: from the release of the reset to the start of
the first upright interval that lasts >= ``RECOVERED_HOLD_S`` (or until the next disturbance or
the end of the trial, if sooner); none if the pendulum is not upright again before the next
disturbance.

Outputs in ``-o DIR``: ``trials/<robot>_<cell>_<k>.npz`` (every sample: t, true state,
measured positions, estimate, command, controller mode code, solver status) and ``.json``
(disturbances, plant events, mode transitions, exception, score), ``summary.json``,
``report.txt`` (the spec's Table VI for our runs + recovery-time distribution), ``figure.png``.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from dp_hardware_bridge import disturbances
from dp_model import wrap_angle
from dp_model.robots import CONTROL_PERIOD_S

PROTOCOL_DIR = Path(__file__).resolve().parent / "protocols"
REPO_ROOT = Path(__file__).resolve().parents[1]
UPRIGHT_TOL_RAD = 0.2
RECOVERED_HOLD_S = 1.0
FIRST_WINDOW_S = 60.0         # the report's first-minute uptime per cell
CELLS = (201, 202, 203, 204)
_INERTIA = ("P1", "P2", "P3", "P6")
_GRAVITY = ("P4", "P5")
_FRICTION = ("b1", "b2", "cf1", "cf2", "d1", "d2")


class CellUnavailable(RuntimeError):
    """A cell's plant parameters are not available (a ``params`` path in cells.yaml that is absent)."""


# ---------------------------------------------------------------- protocol


def load_protocol(name_or_path: str) -> dict[str, Any]:
    """A protocol preset by name (``protocols/<name>.yaml``) or a YAML path."""
    p = Path(name_or_path)
    if not p.suffix:
        p = PROTOCOL_DIR / f"{name_or_path}.yaml"
    if not p.is_file():
        presets = sorted(q.stem for q in PROTOCOL_DIR.glob("*.yaml") if q.stem != "cells")
        raise SystemExit(f"dp-bringup benchmark: protocol {name_or_path!r} not found (presets: {presets})")
    doc = yaml.safe_load(p.read_text()) or {}
    for key in ("schedule", "kinds", "nominal_duration_s"):
        if key not in doc:
            raise ValueError(f"{p}: protocol needs '{key}'")
    disturbances.check_protocol_kinds(doc["kinds"], str(p))
    doc.setdefault("name", p.stem)
    doc["path"] = str(p)
    return doc


def event_count(protocol: dict[str, Any], duration_s: float) -> int:
    s = protocol["schedule"]
    return max(1, int(round(s["count"] * duration_s / float(protocol["nominal_duration_s"]))))


def event_times(protocol: dict[str, Any], duration_s: float, rng: np.random.Generator) -> np.ndarray:
    """Disturbance times (sorted) for a trial of ``duration_s``."""
    s = protocol["schedule"]
    n = event_count(protocol, duration_s)
    if s["type"] == "random_min_gap":
        gap = float(s["min_gap_s"])
        lo = float(s.get("window_start_s", 0.0))
        hi = duration_s - float(s.get("window_end_margin_s", 0.0))
        n = min(n, max(int((hi - lo) // gap) + 1, 0)) if hi > lo else 0
        if n == 0:
            return np.zeros(0)
        slack = hi - lo - (n - 1) * gap
        # Uniform on {lo <= t1, t_{i+1} - t_i >= gap, t_n < hi}: sorted uniforms on the slack.
        return lo + np.sort(rng.uniform(0.0, slack, n)) + gap * np.arange(n)
    if s["type"] == "evenly_spaced_jitter":
        step = duration_s / (n + 1)
        t = step * np.arange(1, n + 1) + rng.uniform(-1.0, 1.0, n) * float(s.get("jitter_s", 0.0))
        return np.sort(np.clip(t, 0.0, duration_s))
    raise ValueError(f"unknown schedule type {s['type']!r}")


def make_disturbances(protocol: dict[str, Any], duration_s: float, robot: str,
                      seed_seq: np.random.SeedSequence) -> list[dict[str, Any]]:
    """The SimPlant disturbance list of one trial (deterministic for ``seed_seq``): times, then
    per time the kind (protocol weights) and its draws (``Disturbance.sample`` of the kind)."""
    rng = np.random.default_rng(seed_seq)
    times = event_times(protocol, duration_s, rng)
    return [d.as_dict() for d in disturbances.sample_protocol(protocol["kinds"], times, robot, rng)]


# ---------------------------------------------------------------- cells


def load_cells(path: str | Path | None = None) -> dict[int, dict[str, Any]]:
    doc = yaml.safe_load(Path(path or PROTOCOL_DIR / "cells.yaml").read_text()) or {}
    return {int(k): dict(v) for k, v in (doc.get("cells") or {}).items()}


def cell_params(cell: int, spec: dict[str, Any]) -> Any:
    """BaseParams of a simulated cell's plant; CellUnavailable if its source file is absent."""
    import dp_model

    src = str(spec.get("params", "shipped"))
    if src == "shipped" or src.startswith("shipped:"):
        p = dp_model.load_shipped(src.partition(":")[2] or "cell203")
    else:
        path = (REPO_ROOT / src).resolve()
        if not path.is_file():
            raise CellUnavailable(f"cell {cell}: plant parameters {path} not found; skipping this cell")
        if path.suffix == ".json":
            d = json.loads(path.read_text())
            vals = {n: float(d[n]) for n in dp_model.PARAM_NAMES if n in d}
            p = dp_model.BaseParams(**vals, provenance={"cell": cell, "source": str(path)})
        else:
            p = dp_model.load_params(path)
    sc = spec.get("scale") or {}
    factors: dict[str, float] = {}
    for group, names in (("inertia", _INERTIA), ("gravity", _GRAVITY), ("friction", _FRICTION)):
        if group in sc:
            factors.update({n: float(sc[group]) for n in names})
    return p.scaled(**factors) if factors else p


# ---------------------------------------------------------------- scoring


def upright_mask(q: np.ndarray, tol: float = UPRIGHT_TOL_RAD) -> np.ndarray:
    """(n,) bool: wrapped |q1 - pi| < tol and |q2| < tol for positions q (n, 2)."""
    e1 = np.abs(wrap_angle(q[:, 0] - math.pi))
    e2 = np.abs(wrap_angle(q[:, 1]))
    return (e1 < tol) & (e2 < tol)


def sample_durations(t: np.ndarray, period_s: float) -> np.ndarray:
    """Time each sample stands for: until the next sample (the last one: one period)."""
    if len(t) == 0:
        return np.zeros(0)
    return np.append(np.diff(t), period_s)


def uptime_s(t: np.ndarray, q: np.ndarray, period_s: float) -> float:
    return float(np.sum(sample_durations(t, period_s)[upright_mask(q)]))


def recovery_times(t: np.ndarray, up: np.ndarray, events: list[dict[str, Any]], end_s: float,
                   hold_s: float = RECOVERED_HOLD_S) -> list[dict[str, Any]]:
    """Per disturbance: time from its end (reset release, pulse end, push) to a lasting upright."""
    dist = [e for e in events if disturbances.is_disturbance_event(e)]
    starts = [float(e.get("t_applied", e["t"])) for e in dist]
    period = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    edges = np.flatnonzero(np.diff(np.concatenate([[0], up.astype(np.int8), [0]])))
    intervals = [(float(t[a]), float(t[b - 1]) + period)
                 for a, b in zip(edges[::2], edges[1::2], strict=True)]
    out = []
    for i, e in enumerate(dist):
        t_end = disturbances.event_end_s(e)
        nxt = min(starts[i + 1] if i + 1 < len(starts) else end_s, end_s)
        rec = None
        for a, b in intervals:
            if b <= t_end:
                continue
            a = max(a, t_end)
            if a >= nxt:
                break
            if min(b, nxt) - a >= hold_s - 1e-9 or b >= nxt - 1e-9:
                rec = a - t_end
                break
        before = up[(t >= starts[i] - 0.05) & (t < starts[i])]
        out.append({"type": e["type"], "t": starts[i], "t_end": t_end, "recovery_s": rec,
                    "was_upright": bool(before.size and before.all())})
    return out


# ---------------------------------------------------------------- one trial


@dataclass
class TrialSpec:
    robot: str
    cell: int
    trial: int
    duration_s: float
    protocol: dict[str, Any]
    seed: int
    out_dir: str
    cell_spec: dict[str, Any] = field(default_factory=dict)
    recovery: dict[str, Any] = field(default_factory=dict)
    adaptation: dict[str, Any] = field(default_factory=dict)
    startup: bool = True            # identify the cell first as the robot file says (dp_nmpc/startup.py)

    @property
    def name(self) -> str:
        return f"{self.robot}_{self.cell}_{self.trial}"


class _Progress:
    """Controller wrapper reporting progress every ``every`` updates."""

    def __init__(self, inner: Any, progress: Any = None, every: int = 2000) -> None:
        self.inner = inner
        self.k = 0
        self.progress = progress
        self.every = every

    def observe_torque(self, t: float, tau_nm: np.ndarray) -> None:
        observe = getattr(self.inner, "observe_torque", None)
        if observe is not None:
            observe(t, tau_nm)

    def observe_position(self, t: float, q_rad: np.ndarray) -> None:
        observe = getattr(self.inner, "observe_position", None)
        if observe is not None:
            observe(t, q_rad)

    def step(self, t: float, x: np.ndarray) -> tuple[np.ndarray, Any]:
        out = self.inner.step(t, x)
        self.k += 1
        if self.progress is not None and self.k % self.every == 0:
            self.progress(self.every)
        return out


def run_trial(spec: TrialSpec, progress: Any = None) -> dict[str, Any]:
    """Run one trial, write its npz + json, return its result dict."""
    import dp_model
    from dp_estimator import EstimatorConfig, VelocityEstimator
    from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
    from dp_nmpc.factory import build_controller

    from .closed_loop import run_closed_loop

    t_wall = time.perf_counter()
    ss = np.random.SeedSequence([spec.seed, spec.cell, spec.trial])
    ss_dist, ss_plant = ss.spawn(2)
    plant_params = cell_params(spec.cell, spec.cell_spec)
    dist = make_disturbances(spec.protocol, spec.duration_s, spec.robot, ss_dist)
    pcfg = SimPlantConfig(robot=spec.robot, seed=int(ss_plant.generate_state(1)[0]),
                          disturbances=json.dumps(dist), **(spec.cell_spec.get("plant") or {}))
    plant = SimPlant(pcfg, plant_params)
    ctrl = build_controller(spec.robot, "compliant", dp_model.load_shipped(), recovery=spec.recovery,
                            adaptation=spec.adaptation, startup=None if spec.startup else False)
    tap = _Progress(ctrl, progress)
    try:
        log = run_closed_loop(plant, tap, spec.duration_s, VelocityEstimator(EstimatorConfig()))
    finally:
        ctrl.close()
    if progress is not None:
        progress(tap.k % tap.every)
    mode = log.mode
    record = ctrl.record()
    end_s = float(log.t[-1] + pcfg.period_s) if len(log.t) else 0.0
    up = upright_mask(log.q_meas)
    score = uptime_s(log.t, log.q_meas, pcfg.period_s)
    early = log.t < FIRST_WINDOW_S
    rec = recovery_times(log.t, up, plant.events, end_s)
    exc = plant.exception_info
    base = Path(spec.out_dir) / "trials" / spec.name
    base.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(base.with_suffix(".npz"), t=log.t, x_true=log.x_true, q_meas=log.q_meas,
                        x_est=log.x_est, u=log.u, mode=mode, status=log.status,
                        period_s=pcfg.period_s, duration_s=spec.duration_s)
    result = {
        "name": spec.name, "robot": spec.robot, "cell": spec.cell, "trial": spec.trial,
        "protocol": spec.protocol["name"], "duration_s": spec.duration_s, "seed": spec.seed,
        "uptime_s": score, "uptime_fraction": score / spec.duration_s,
        "uptime_first_60_s": uptime_s(log.t[early], log.q_meas[early], pcfg.period_s),
        "simulated_s": end_s, "exception": exc["type"] if exc else None,
        "exception_message": exc["message"] if exc else None,
        "max_abs_dq_rad_s": float(np.abs(log.x_true[:, 2:]).max()) if len(log.t) else 0.0,
        "max_abs_u_nm": float(np.abs(log.u).max()) if len(log.t) else 0.0,
        "max_abs_u_passive_nm": float(np.abs(log.u[:, 1 if spec.robot == "pendubot" else 0]).max())
        if len(log.t) else 0.0,
        "swing_ups": record.swing_ups, "mode_transitions": len(record.transitions),
        "adaptations": [{k: v for k, v in a.items() if k != "params"} for a in record.adaptations],
        "candidate_switches": record.switches,
        "candidates": record.candidates,
        "recoveries": rec, "disturbances": dist, "wall_s": time.perf_counter() - t_wall,
        "npz": str(base.with_suffix(".npz")),
    }
    meta = {**result, "events": plant.events, "transitions": record.transitions,
            "adaptations": record.adaptations,
            "plant_config": {k: getattr(pcfg, k) for k in pcfg.__dataclass_fields__ if k != "disturbances"},
            "plant_params": plant_params.values()}
    base.with_suffix(".json").write_text(json.dumps(meta, indent=1, default=float))
    return result


_QUEUE: Any = None


def _init_worker(q: Any) -> None:
    global _QUEUE
    _QUEUE = q
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def _worker(spec: TrialSpec) -> dict[str, Any]:
    q = _QUEUE

    def progress(k: int) -> None:
        if q is not None:
            q.put(k)

    try:
        return run_trial(spec, progress)
    except Exception as e:  # noqa: BLE001 - report, keep the other trials running
        import traceback

        return {"name": spec.name, "robot": spec.robot, "cell": spec.cell, "trial": spec.trial,
                "error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()}


# ---------------------------------------------------------------- summary


def summarise(results: list[dict[str, Any]], duration_s: float) -> dict[str, Any]:
    ok = [r for r in results if "error" not in r]
    s = np.array([r["uptime_s"] for r in ok]) if ok else np.zeros(0)
    cells = sorted({r["cell"] for r in ok})
    rec = [x["recovery_s"] for r in ok for x in r["recoveries"] if x["type"] == "reset"]
    by_type: dict[str, Any] = {}
    for typ in disturbances.sampled_kinds():
        items = [x for r in ok for x in r["recoveries"] if x["type"] == typ]
        vals = np.array([x["recovery_s"] for x in items if x["recovery_s"] is not None])
        by_type[typ] = {
            "count": len(items), "recovered": int(vals.size),
            "stayed_upright": sum(1 for x in items if x["recovery_s"] == 0.0),
            "median_s": float(np.median(vals)) if vals.size else None,
            "p90_s": float(np.percentile(vals, 90)) if vals.size else None,
            "max_s": float(vals.max()) if vals.size else None,
            "mean_s": float(vals.mean()) if vals.size else None,
        }
    return {
        "trials": len(ok), "errors": [r for r in results if "error" in r],
        "uptime_s_mean": float(s.mean()) if s.size else None,
        "uptime_s_sd": float(s.std(ddof=1)) if s.size > 1 else None,
        "uptime_s_min": float(s.min()) if s.size else None,
        "uptime_s_max": float(s.max()) if s.size else None,
        "uptime_fraction_mean": float(np.mean([r["uptime_fraction"] for r in ok])) if ok else None,
        "cell_uptime_s_mean": {str(c): float(np.mean([r["uptime_s"] for r in ok if r["cell"] == c]))
                               for c in cells},
        # The first minute on a cell: what an unknown cell gives before anything is learnt on it.
        "cell_first_60_s_fraction_mean": {str(c): _first_window_mean(ok, c) for c in cells},
        "zero_score_trials": int(np.sum(s <= 0.0)),
        "exceptions": {"velocity": sum(r["exception"] == "velocity" for r in ok),
                       "torque": sum(r["exception"] == "torque" for r in ok)},
        "status": {"SUCCESS": sum(r["exception"] is None for r in ok),
                   "FAILED": sum(r["exception"] is not None for r in ok)},
        "max_abs_dq_rad_s": max((r["max_abs_dq_rad_s"] for r in ok), default=None),
        "max_abs_u_nm": max((r["max_abs_u_nm"] for r in ok), default=None),
        "max_abs_u_passive_nm": max((r["max_abs_u_passive_nm"] for r in ok), default=None),
        "recovery_after_reset_s": [None if v is None else float(v) for v in rec],
        "recovery_by_type": by_type,
        "adaptation": _adaptation_summary(ok),
        "duration_s": duration_s,
    }


def _first_window_mean(ok: list[dict[str, Any]], cell: int) -> float | None:
    """Mean share of the first ``FIRST_WINDOW_S`` upright over a cell's trials (None: no record)."""
    v = [r["uptime_first_60_s"] / min(FIRST_WINDOW_S, r["duration_s"])
         for r in ok if r["cell"] == cell and "uptime_first_60_s" in r]
    return float(np.mean(v)) if v else None


def _adaptation_summary(ok: list[dict[str, Any]]) -> dict[str, Any]:
    """Online identifications over the trials: how many, adopted, when the first was adopted."""
    recs = [a for r in ok for a in r.get("adaptations", []) if a.get("state") == "done"]
    first = [min(a["t_ready"] for a in r["adaptations"] if a.get("adopted"))
             for r in ok if any(a.get("adopted") for a in r.get("adaptations", []))]
    work = np.array([a["cpu_s"] for a in recs if "cpu_s" in a])
    modelled = np.array([a["compute_s"] for a in recs if "compute_s" in a])
    return {"identifications": len(recs), "adopted": sum(bool(a.get("adopted")) for a in recs),
            "candidate_switches": sum(len(r.get("candidate_switches", [])) for r in ok),
            "trials_adopted": len(first),
            "first_adoption_s_median": float(np.median(first)) if first else None,
            "work_s_median": float(np.median(work)) if work.size else None,
            "work_s_max": float(work.max()) if work.size else None,
            "modelled_s_median": float(np.median(modelled)) if modelled.size else None}


def format_table(summaries: dict[str, dict[str, Any]], cells: list[int], protocol: str, duration_s: float
                 ) -> str:
    """The spec's Table VI layout, one column per robot."""
    robots = list(summaries)

    def row(label: str, fn) -> str:
        return f"{label:<34}" + "".join(f"{fn(summaries[r]):>22}" for r in robots)

    def f2(v: Any) -> str:
        return "-" if v is None else f"{v:.2f}"

    n = {r: summaries[r]["trials"] for r in robots}
    lines = [f"Simulated benchmark, protocol '{protocol}', {duration_s:g}-s trials; scores = uptime in s",
             f"(measured |wrap(q1 - pi)| < {UPRIGHT_TOL_RAD} rad and |wrap(q2)| < {UPRIGHT_TOL_RAD} rad)",
             f"{'':<34}" + "".join(f"{r.capitalize():>22}" for r in robots),
             row("All-cell mean +- sample SD",
                 lambda s: f"{f2(s['uptime_s_mean'])} +- {f2(s['uptime_s_sd'])}"),
             row("All-cell range", lambda s: f"{f2(s['uptime_s_min'])}--{f2(s['uptime_s_max'])}")]
    for c in cells:
        lines.append(row(f"Cell {c} mean", lambda s, c=c: f2(s["cell_uptime_s_mean"].get(str(c)))))
    for c in cells:
        lines.append(row(f"Cell {c} first {FIRST_WINDOW_S:g} s, mean",
                         lambda s, c=c: "-" if s["cell_first_60_s_fraction_mean"].get(str(c)) is None
                         else f"{100 * s['cell_first_60_s_fraction_mean'][str(c)]:.1f}%"))
    lines += [
        row("Zero-score trials", lambda s: f"{s['zero_score_trials']} / {s['trials']}"),
        row("Status SUCCESS / FAILED", lambda s: f"{s['status']['SUCCESS']} / {s['status']['FAILED']}"),
        row("Trials that raised (not scored)", lambda s: str(len(s["errors"]))),
        row("Velocity-limit exceptions", lambda s: str(s["exceptions"]["velocity"])),
        row("Torque-limit exceptions", lambda s: str(s["exceptions"]["torque"])),
        row(f"Mean fraction of {duration_s:g} s",
            lambda s: "-" if s["uptime_fraction_mean"] is None
            else f"{100 * s['uptime_fraction_mean']:.1f}%"),
        row("Peak |dq| (true), rad/s", lambda s: f2(s["max_abs_dq_rad_s"])),
        row("Peak |u| main / passive, N m",
            lambda s: f"{f2(s['max_abs_u_nm'])} / {s['max_abs_u_passive_nm']:g}"
            if s["max_abs_u_nm"] is not None else "-"),
        "",
        "Recovery time after a disturbance (end of the disturbance -> upright for >= 1 s):",
    ]
    for r in robots:
        for typ, b in summaries[r]["recovery_by_type"].items():
            if b["count"]:
                lines.append(f"  {r:<9} {typ:<6} n={b['count']:<3} recovered {b['recovered']:<3} "
                             f"(never left upright {b['stayed_upright']}), median {f2(b['median_s'])} s, "
                             f"p90 {f2(b['p90_s'])} s, max {f2(b['max_s'])} s")
    ads = {r: summaries[r].get("adaptation") or {} for r in robots}
    if any(a.get("identifications") for a in ads.values()):
        lines += ["", "Online identification (dp_nmpc/adaptive.py; adopted only while braking):"]
        for r, a in ads.items():
            lines.append(f"  {r:<9} {a['identifications']} identifications, {a['adopted']} adopted, in "
                         f"{a['trials_adopted']} of {n[r]} trials; first adoption at median "
                         f"{f2(a['first_adoption_s_median'])} s; work median {f2(a['work_s_median'])} s, "
                         f"max {f2(a['work_s_max'])} s (measured CPU); modelled median "
                         f"{f2(a.get('modelled_s_median'))} s (counted as simulated time); "
                         f"{a.get('candidate_switches', 0)} candidate switches after lost swing-ups")
    return "\n".join(lines)


def plot_summary(results: list[dict[str, Any]], cells: list[int], path: Path, duration_s: float
                 ) -> Path | None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    ok = [r for r in results if "error" not in r]
    robots = sorted({r["robot"] for r in ok})
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    ax = axes[0]
    for i, rb in enumerate(robots):
        for j, c in enumerate(cells):
            v = [r["uptime_s"] for r in ok if r["robot"] == rb and r["cell"] == c]
            x = j + (i - (len(robots) - 1) / 2) * 0.3
            ax.bar(x, np.mean(v) if v else 0, width=0.28, alpha=0.5, color=f"C{i}",
                   label=rb if j == 0 else None)
            ax.plot([x] * len(v), v, "k.", ms=5)
    ax.set_xticks(range(len(cells)), [str(c) for c in cells])
    ax.set_xlabel("cell")
    ax.set_ylabel("uptime (s)")
    ax.axhline(0.8 * duration_s, color="gray", ls="--", lw=0.8, label="80 % target")
    ax.set_ylim(0, duration_s)
    ax.legend(fontsize=8)
    ax.set_title("uptime per trial (dots) and cell mean (bars)")
    ax = axes[1]
    for i, rb in enumerate(robots):
        v = [x["recovery_s"] for r in ok if r["robot"] == rb for x in r["recoveries"]
             if x["type"] == "reset" and x["recovery_s"] is not None]
        if v:
            ax.hist(v, bins=20, alpha=0.5, color=f"C{i}", label=f"{rb} (n={len(v)})")
    ax.set_xlabel("recovery time after reset release (s)")
    ax.set_ylabel("count")
    ax.legend(fontsize=8)
    ax.set_title("recovery after resets")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ---------------------------------------------------------------- CLI


def add_parser(sub: Any) -> None:
    p = sub.add_parser("benchmark", help="organizer-style disturbance benchmark (lock-step, no ROS)")
    p.add_argument("--robot", required=True,
                   help="acrobot, pendubot, or both comma-separated")
    p.add_argument("--cells", default="201,202,203,204")
    p.add_argument("--trials", type=int, default=4)
    p.add_argument("--duration", type=float, default=300.0, help="trial length, simulated s")
    p.add_argument("--protocol", default="default", help="preset name (default, aio3) or a YAML path")
    p.add_argument("--jobs", type=int, default=max(1, (os.cpu_count() or 2) - 1))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--recovery", default="{}", help="JSON object of RecoveryConfig overrides")
    p.add_argument("--adapt", action=argparse.BooleanOptionalAction, default=True,
                   help="online identification and re-planning after a lost swing-up "
                        "(dp_nmpc/adaptive.py; the controller starts from the shipped cell-203 model "
                        "either way); --no-adapt: the cell-203 model throughout")
    p.add_argument("--adaptation", default="{}", help="JSON object of AdaptationConfig overrides")
    p.add_argument("--startup", action=argparse.BooleanOptionalAction, default=True,
                   help="identify each cell before its first swing-up as the robot file says")
    p.add_argument("-o", "--output", required=True, help="output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def run_benchmark(robots: list[str], cells: list[int], trials: int, duration_s: float, protocol: str,
                  jobs: int, seed: int, out_dir: Path, recovery: dict[str, Any] | None = None,
                  quiet: bool = False, adaptation: dict[str, Any] | None = None,
                  startup: bool = True) -> dict[str, Any]:
    from tqdm import tqdm

    prot = load_protocol(protocol)
    cell_specs = load_cells()
    out_dir.mkdir(parents=True, exist_ok=True)
    skipped: dict[int, str] = {}
    run_cells = []
    for c in cells:
        if c not in cell_specs:
            raise SystemExit(f"dp-bringup benchmark: unknown cell {c} (cells.yaml has {sorted(cell_specs)})")
        try:
            cell_params(c, cell_specs[c])
            run_cells.append(c)
        except CellUnavailable as e:
            skipped[c] = str(e)
            print(f"[benchmark] {e}", file=sys.stderr)
    adaptation = {"enabled": False, **(adaptation or {})}
    specs = [TrialSpec(rb, c, k, duration_s, prot, seed, str(out_dir), cell_specs[c], dict(recovery or {}),
                       dict(adaptation), startup)
             for rb in robots for c in run_cells for k in range(trials)]
    adapt_on = bool(adaptation["enabled"])
    print(f"[benchmark] {len(specs)} trials ({','.join(robots)}; cells {run_cells}; "
          f"{trials} x {duration_s:g} s; "
          f"protocol {prot['name']}), {jobs} worker process(es), lock-step closed loop without ROS "
          f"(SimPlant -> VelocityEstimator -> "
          f"{'StartupController(' if startup else ''}"
          f"{'AdaptiveController' if adapt_on else 'RecoveringController'}(RtiController)"
          f"{')' if startup else ''})", flush=True)
    t0 = time.perf_counter()
    from dp_msgs_py.runtime import CpuSteal

    steal = CpuSteal().start()          # reported: the host's share of the CPU time while it ran
    total_steps = sum(int(round(s.duration_s / CONTROL_PERIOD_S)) for s in specs)
    results: list[dict[str, Any]] = []
    bar = tqdm(total=total_steps * CONTROL_PERIOD_S, unit="sim s", disable=quiet or None,
               bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} sim s [{elapsed}<{remaining}]")
    tbar = tqdm(total=len(specs), unit="trial", disable=quiet or None)
    ctx = mp.get_context("spawn")
    q = ctx.Manager().Queue() if jobs > 1 else None

    def drain() -> None:
        while q is not None and not q.empty():
            bar.update(q.get() * CONTROL_PERIOD_S)

    if jobs <= 1:
        for s in specs:
            results.append(_worker_inline(s, lambda k: bar.update(k * CONTROL_PERIOD_S)))
            tbar.update(1)
    else:
        with ctx.Pool(min(jobs, len(specs)), initializer=_init_worker, initargs=(q,)) as pool:
            pending = [pool.apply_async(_worker, (s,)) for s in specs]
            while pending:
                time.sleep(0.5)
                drain()
                for a in [a for a in pending if a.ready()]:
                    pending.remove(a)
                    results.append(a.get())
                    tbar.update(1)
            drain()
    bar.close()
    tbar.close()
    results.sort(key=lambda r: (r["robot"], r["cell"], r["trial"]))
    for r in results:
        if "error" in r:
            print(f"[benchmark] trial {r['name']} failed: {r['error']}\n{r.get('traceback', '')}",
                  file=sys.stderr)
    summaries = {rb: summarise([r for r in results if r["robot"] == rb], duration_s) for rb in robots}
    table = format_table(summaries, run_cells, prot["name"], duration_s)
    adapt_extra = {k: v for k, v in (adaptation or {}).items() if k != "enabled"}
    cmd = " ".join(["dp-bringup", "benchmark", "--robot", ",".join(robots), "--cells",
                    ",".join(map(str, cells)), "--trials", str(trials), "--duration", f"{duration_s:g}",
                    "--protocol", protocol, "--jobs", str(jobs), "--seed", str(seed),
                    "--adapt" if adapt_on else "--no-adapt"]
                   + ([] if startup else ["--no-startup"])
                   + (["--recovery", shlex.quote(json.dumps(recovery))] if recovery else [])
                   + (["--adaptation", shlex.quote(json.dumps(adapt_extra))] if adapt_extra else [])
                   + ["-o", str(out_dir)])
    from .provenance import controller_configs, describe_machine, provenance

    config = {"protocol": prot, "cells": {str(c): cell_specs[c] for c in run_cells},
              "controllers": {rb: controller_configs(rb, "compliant", recovery, adaptation) for rb in robots}}
    summary = {
        "command": cmd, "provenance": provenance(config, seed),
        "protocol": dict(prot), "cells": run_cells, "skipped_cells": skipped,
        "trials_per_cell": trials, "duration_s": duration_s, "seed": seed,
        "runner": "lock-step closed loop without ROS (dp_bringup.closed_loop.run_closed_loop: SimPlant, "
                  "VelocityEstimator, RecoveringController wrapping RtiController), multiprocessing workers",
        "uptime_definition": f"measured positions: |wrap(q1 - pi)| < {UPRIGHT_TOL_RAD} rad and "
                             f"|wrap(q2)| < {UPRIGHT_TOL_RAD} rad; a sample counts until the next one",
        "controller_params": (("identified before the first swing-up (dp_nmpc.startup), prior: shipped "
                               "cell203" if startup else "shipped cell203 at the start")
                              + ("; online identification and re-planning after a lost swing-up "
                                 "(dp_nmpc.adaptive)" if adapt_on else "")),
        "cell_specs": {str(c): cell_specs[c] for c in run_cells},
        "recovery_overrides": recovery or {}, "adaptation": adaptation,
        "wall_s": time.perf_counter() - t0, "host_steal_fraction": steal.fraction,
        "robots": summaries,
        "trials": [{k: v for k, v in r.items() if k not in ("disturbances", "traceback")} for r in results],
    }
    for rb in robots:
        summary[f"{rb}_uptime_s_mean"] = summaries[rb]["uptime_s_mean"]
        summary[f"{rb}_uptime_fraction_mean"] = summaries[rb]["uptime_fraction_mean"]
    ok = [r for r in results if "error" not in r]
    summary["uptime_s_mean"] = float(np.mean([r["uptime_s"] for r in ok])) if ok else None
    summary["uptime_fraction_mean"] = float(np.mean([r["uptime_fraction"] for r in ok])) if ok else None
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1, default=float))
    pv = summary["provenance"]
    report = table + (f"\n\ncommand: {cmd}\ncommit {pv['git_commit']}, config sha256 "
                      f"{pv['config_sha256'][:16]}, seed {seed}; {describe_machine()}\n"
                      f"wall time: {summary['wall_s']:.0f} s ({steal.describe()})\n")
    if skipped:
        report += "".join(f"skipped: {m}\n" for m in skipped.values())
    (out_dir / "report.txt").write_text(report)
    fig = plot_summary(results, run_cells, out_dir / "figure.png", duration_s)
    summary["figure"] = str(fig) if fig else None
    print(report)
    print(f"[benchmark] {out_dir / 'summary.json'}, {out_dir / 'report.txt'}" + (f", {fig}" if fig else ""))
    return summary


def _worker_inline(spec: TrialSpec, progress: Any) -> dict[str, Any]:
    global _QUEUE
    _QUEUE = None
    try:
        return run_trial(spec, progress)
    except CellUnavailable:
        raise
    except Exception as e:  # noqa: BLE001
        import traceback

        return {"name": spec.name, "robot": spec.robot, "cell": spec.cell, "trial": spec.trial,
                "error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()}


def benchmark_main(a: argparse.Namespace) -> int:
    robots = [r.strip() for r in a.robot.split(",") if r.strip()]
    for r in robots:
        if r not in ("acrobot", "pendubot"):
            raise SystemExit(f"dp-bringup benchmark: unknown robot {r!r}")
    cells = [int(c) for c in a.cells.split(",") if c.strip()]
    rec = json.loads(a.recovery or "{}")
    adaptation = {**json.loads(a.adaptation or "{}"), "enabled": bool(a.adapt)}
    summary = run_benchmark(robots, cells, a.trials, a.duration, a.protocol, a.jobs, a.seed, Path(a.output),
                            rec, a.quiet, adaptation, a.startup)
    errors = sum(len(summary["robots"][r]["errors"]) for r in robots)
    return 1 if errors or not summary["cells"] else 0


__all__ = ["load_protocol", "make_disturbances", "run_benchmark", "run_trial", "upright_mask", "uptime_s"]
