"""RealAIGym-style robustness benchmark in simulation (``dp-bringup robustness``).

The protocol of the RealAIGym robustness leaderboard (``dfki-ric-underactuated-lab/double_pendulum``,
``leaderboard/robustness/``) at CloudPendulum scale: 10-s swing-up trials from hanging at rest,
one perturbation at a time, each family swept over a grid of values.  Every trial is the
lock-step closed loop the benchmark runs (``closed_loop.run_closed_loop``: ``SimPlant`` with
the shipped realism -> ``VelocityEstimator`` -> the controller ``dp-bringup sim`` builds with
``dp_nmpc.factory.build_controller``: shipped reference, NMPC with recovery, adaptation off
unless asked) in a worker process.

Families (``FAMILIES``; the plant's other settings are the shipped SimPlant defaults):

- ``model``: each base parameter P1..P6 of the plant alone x 21 factors in [0.8, 1.2]
  (step 0.02), and friction (b1, b2, cf1, cf2 together) x 21 factors in [0.25, 4]
  (geometric: 0.5 and 2 are grid points); 147 trials, the controller keeps cell 203;
- ``velocity_noise``: white noise on the hardware velocity, sigma 0-0.5 rad/s (21 values);
- ``torque_noise``: white torque on the active joint, sigma 0-0.02 N m (21);
- ``torque_response``: first-order motor lag, time constant 0-25 ms (21);
- ``delay``: measurement delay in **whole samples**, 0-8 samples = 0-20 ms (9 values; the
  sample carries values that many periods old, its stamp is current);
- ``velocity_lag``: lag of the hardware velocity, 0-6 ms (21);
- ``jitter``: the real cell-202 control run's sample steps replayed from its start, their
  deviation from 2.5 ms scaled 0-2x (21).

Success (stricter than RealAIGym's, which counts entering the box at any time): the true
state at 10 s is within (0.1 rad, 0.1 rad, 0.5 rad/s, 0.5 rad/s) of upright (wrapped angles),
the passive command was identically 0, no platform exception, and |main command| <= 0.13 N m
throughout.  A family's score is its share of successes, the overall score the mean of the
seven.  The RealAIGym criterion (box entered at any time) is recorded per trial too.

``--quick``: the grid's indices 5 and 15 of the model sweeps (x0.9 / x1.1, friction x0.5 / x2)
and 5, 15, 20 of the others (delay: 2, 4, 8 samples); 32 trials per robot.

``--monte-carlo N``: N trials per robot with every family drawn at once (``draw_combined``;
its own seed, ``--mc-seed``, which nobody should tune on). ``--mc-reading-age-ms A`` adds to each
a reading age (``SimPlantConfig.reading_age_max_s`` ~ U(0, A), decision 0048) from a stream of
its own: the other draws stay the same. ``--mc-nominal FAMILIES`` leaves the listed families out
of every draw (the plant's defaults, as in the grid), the other draws and the noise seeds as
they were: an ablation, to tell which families cost the lost trials (``dp-bringup
robustness-diff --ablation`` pairs it with the full draws).

Outputs (``-o DIR``): ``report.txt`` (score table per robot), ``robustness.json`` (every
trial; ``first_swing_up``: its start and end, what followed it and why, and the platform
stalls within it, for telling why a first attempt was lost), ``figure.png`` (success against
value, one panel per family; the model family as two panels: P1..P6 and friction).  Same seed,
same table.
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
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dp_model import wrap_angle

FAMILIES = ("model", "velocity_noise", "torque_noise", "torque_response", "delay", "velocity_lag", "jitter")
FAMILY_TITLES = {
    "model": "model (P1..P6 x0.8-1.2, friction x0.25-4)",
    "velocity_noise": "velocity noise (0-0.5 rad/s)",
    "torque_noise": "torque noise (0-0.02 N m)",
    "torque_response": "torque response (T 0-25 ms)",
    "delay": "measurement delay (0-20 ms, whole samples)",
    "velocity_lag": "hardware-velocity lag (0-6 ms)",
    "jitter": "sample-time jitter (cell 202 x0-2)",
}
BASE_PARAMS = ("P1", "P2", "P3", "P4", "P5", "P6")
FRICTION = ("b1", "b2", "cf1", "cf2")
DURATION_S = 10.0
PERIOD_S = 0.0025
BOX = (0.1, 0.1, 0.5, 0.5)          # |wrap(q1 - pi)|, |wrap(q2)| rad, |dq1|, |dq2| rad/s
QUICK_MODEL_INDICES = (5, 15)
QUICK_INDICES = (5, 15, 20)
QUICK_DELAY_STEPS = (2, 4, 8)

#: Knob -> (family, unit) of every perturbation a trial can carry.
KNOBS: dict[str, tuple[str, str]] = {
    **{p: ("model", "x") for p in BASE_PARAMS},
    "friction": ("model", "x"),
    "velocity_noise_rad_s": ("velocity_noise", "rad/s"),
    "torque_noise_nm": ("torque_noise", "N m"),
    "torque_time_constant_s": ("torque_response", "s"),
    "measurement_delay_steps": ("delay", "samples"),
    "velocity_lag_s": ("velocity_lag", "s"),
    "jitter_scale": ("jitter", "x"),
    "reading_age_max_s": ("monte_carlo", "s"),   # only drawn with --mc-reading-age-ms (decision 0048)
}


# ---------------------------------------------------------------- grid


def _sweep(knob: str, values: np.ndarray, quick: bool, indices: tuple[int, ...]) -> list[tuple[str, float]]:
    idx = indices if quick else range(len(values))
    return [(knob, round(float(values[i]), 12)) for i in idx]


def family_grid(family: str, quick: bool = False) -> list[tuple[str, float]]:
    """The (knob, value) perturbations of one family, in grid order."""
    lin21 = np.linspace(0.0, 1.0, 21)
    if family == "model":
        out: list[tuple[str, float]] = []
        for p in BASE_PARAMS:
            out += _sweep(p, np.round(0.8 + 0.4 * lin21, 12), quick, QUICK_MODEL_INDICES)
        return out + _sweep("friction", 0.25 * 16.0 ** lin21, quick, QUICK_MODEL_INDICES)
    if family == "delay":
        steps = QUICK_DELAY_STEPS if quick else range(9)
        return [("measurement_delay_steps", float(k)) for k in steps]
    knob, top = {"velocity_noise": ("velocity_noise_rad_s", 0.5),
                 "torque_noise": ("torque_noise_nm", 0.02),
                 "torque_response": ("torque_time_constant_s", 0.025),
                 "velocity_lag": ("velocity_lag_s", 0.006),
                 "jitter": ("jitter_scale", 2.0)}[family]
    return _sweep(knob, top * lin21, quick, QUICK_INDICES)


def draw_combined(rng: np.random.Generator) -> dict[str, float]:
    """One Monte Carlo plant: every family at once, moderate ranges (not the grid's extremes).

    P1..P6 each x exp(N(0, 0.05)) (clipped to [0.8, 1.2]); friction x log-uniform [0.5, 2];
    velocity noise U(0, 0.2) rad/s; torque noise U(0, 0.01) N m; torque lag U(0, 10) ms;
    delay 0, 1 or 2 samples; velocity lag U(1.5, 4.5) ms; jitter scale U(0, 1.5) from a random
    start of the replayed sequence.
    """
    d: dict[str, float] = {p: float(np.clip(math.exp(rng.normal(0.0, 0.05)), 0.8, 1.2)) for p in BASE_PARAMS}
    d["friction"] = float(2.0 ** rng.uniform(-1.0, 1.0))
    d["velocity_noise_rad_s"] = float(rng.uniform(0.0, 0.2))
    d["torque_noise_nm"] = float(rng.uniform(0.0, 0.01))
    d["torque_time_constant_s"] = float(rng.uniform(0.0, 0.010))
    d["measurement_delay_steps"] = float(rng.integers(0, 3))
    d["velocity_lag_s"] = float(rng.uniform(0.0015, 0.0045))
    d["jitter_scale"] = float(rng.uniform(0.0, 1.5))
    d["jitter_start"] = float(rng.integers(0, 6311))
    return d


# ---------------------------------------------------------------- one trial


@dataclass(frozen=True)
class TrialSpec:
    """One trial: robot, the perturbations (knob -> value), seeds and the controller options."""

    index: int
    robot: str
    family: str                     # a FAMILIES name, or "monte_carlo"
    perturbation: dict[str, float]
    seed: int
    duration_s: float = DURATION_S
    params_file: str = ""           # controller model ("" = shipped cell 203)
    recovery: bool = True
    adapt: bool = False
    startup: bool | dict[str, Any] | None = None   # identification before the first swing-up
                                                   # (None: robot file; a dict: its overrides)
    recovery_overrides: dict[str, Any] = field(default_factory=dict)
    nmpc_overrides: dict[str, Any] = field(default_factory=dict)
    estimator_overrides: dict[str, Any] = field(default_factory=dict)   # EstimatorConfig fields

    @property
    def name(self) -> str:
        knobs = ",".join(f"{k}={v:.6g}" for k, v in self.perturbation.items())
        return f"{self.robot}/{self.family}/{knobs or 'nominal'}"


def plant_setup(perturbation: dict[str, float], base_params: Any, period_s: float = PERIOD_S
                ) -> tuple[Any, dict[str, Any]]:
    """(plant BaseParams, SimPlantConfig overrides) of a perturbation dict (knob -> value)."""
    unknown = sorted(set(perturbation) - set(KNOBS) - {"jitter_start"})
    if unknown:
        raise ValueError(f"unknown perturbation knob(s) {unknown} (known: {sorted(KNOBS)})")
    factors: dict[str, float] = {}
    over: dict[str, Any] = {}
    for k, v in perturbation.items():
        if k in BASE_PARAMS:
            factors[k] = factors.get(k, 1.0) * v
        elif k == "friction":
            factors.update({n: factors.get(n, 1.0) * v for n in FRICTION})
        elif k == "measurement_delay_steps":
            if v != int(v) or v < 0:
                raise ValueError(f"measurement_delay_steps must be a whole number >= 0, got {v}")
            over["measurement_latency_steps"] = int(v)
        elif k == "jitter_scale":
            over["jitter_replay"] = "cell202"
            over["jitter_replay_scale"] = float(v)
            over["jitter_replay_start"] = int(perturbation.get("jitter_start", 0))
        elif k != "jitter_start":
            over[k] = float(v)
    return (base_params.scaled(**factors) if factors else base_params), over


def steps_for(config: Any, duration_s: float) -> int:
    """Control periods until the plant's clock reaches ``duration_s`` (jittered steps included)."""
    from dp_hardware_bridge.sim_plant import STEP_SEQUENCE_NOMINAL_S, load_step_sequence

    n = int(round(duration_s / config.period_s))
    if not config.jitter_replay:
        return n
    seq = load_step_sequence(config.jitter_replay)
    idx = (config.jitter_replay_start + np.arange(2 * n)) % len(seq)
    h = np.maximum(config.period_s + config.jitter_replay_scale * (seq[idx] - STEP_SEQUENCE_NOMINAL_S),
                   0.1 * config.period_s)
    # The plant's time is k * period + the summed deviations: the same sum in the same order.
    t = config.period_s * np.arange(1, 2 * n + 1) + np.cumsum(h - config.period_s)
    return int(np.searchsorted(t, duration_s - 1e-9) + 1)


def build_controller(spec: TrialSpec, params: Any) -> Any:
    """The controller ``dp-bringup sim`` runs for these options (compliant mode; with simulated
    time the node runs online adaptation inline, as here)."""
    from dp_nmpc.factory import build_controller as build

    recovery: bool | dict[str, Any] = dict(spec.recovery_overrides) if spec.recovery else False
    adaptation: bool | dict[str, Any] = ({"executor": "inline", "enabled": True}
                                         if spec.recovery and spec.adapt else False)
    return build(spec.robot, "compliant", params, nmpc=dict(spec.nmpc_overrides), recovery=recovery,
                 adaptation=adaptation, startup=spec.startup if spec.recovery else False)


def _box_error(x: np.ndarray) -> np.ndarray:
    """(4,) |wrap(q1 - pi)|, |wrap(q2)|, |dq1|, |dq2| of a state or (n, 4) of states."""
    x = np.atleast_2d(x)
    e1 = np.abs(wrap_angle(x[:, 0] - math.pi))
    e2 = np.abs(wrap_angle(x[:, 1]))
    return np.stack([e1, e2, np.abs(x[:, 2]), np.abs(x[:, 3])], axis=1)


def first_swing_up(t: np.ndarray, mode: np.ndarray, transitions: Sequence[dict[str, Any]] = (),
                   stall_s: float | None = None) -> dict[str, Any] | None:
    """The first swing-up of a run from its per-sample times ``t`` (n,) s and mode codes (n,):
    start and end (s), what followed (``HOLD``, ``BRAKE`` = lost, or ``END`` of the run), the
    recovery's reason for leaving it (its first transition from SWING_UP, "" if none) and how
    many sample steps within it were platform stalls (longer than ``stall_s``; default the
    NMPC's ``stall_gap_s``); None without one."""
    from dp_nmpc.config import NmpcConfig
    from dp_nmpc.interface import Mode

    names = {m.code: m.value for m in Mode}
    gap = NmpcConfig().stall_gap_s if stall_s is None else float(stall_s)
    t, mode = np.asarray(t, dtype=float), np.asarray(mode)
    on = np.flatnonzero(mode == Mode.SWING_UP.code)
    if on.size == 0:
        return None
    i0 = int(on[0])
    after = np.flatnonzero(mode[i0:] != Mode.SWING_UP.code)
    i1 = i0 + int(after[0]) if after.size else t.size - 1
    ended = names.get(int(mode[i1]), str(int(mode[i1]))) if after.size else "END"
    steps = np.diff(t[i0:i1 + 1])
    reason = next((str(tr.get("reason", "")) for tr in transitions
                   if tr.get("from") == Mode.SWING_UP.value), "")
    return {"start_s": float(t[i0]), "end_s": float(t[i1]), "ended": ended, "reason": reason,
            "stalls": int((steps > gap).sum())}


#: the startup identification's verdict, kept with each trial
STARTUP_FIELDS = ("adopt", "reason", "measurement_delay_samples", "restamp_samples", "torque_lag_s",
                  "measurement_delay_compensated_s", "stalls_predicted_samples", "min_inertia_ratio",
                  "max_inertia_gravity_change", "torque_lag_compensated_s", "fit_band_hz", "timing_sd_s")


def run_trial(spec: TrialSpec) -> dict[str, Any]:
    """Run one trial and judge it; returns a JSON-ready dict (never raises for a trial's failure)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    t_wall = time.perf_counter()
    try:
        return _run_trial(spec, t_wall)
    except Exception as e:  # noqa: BLE001 - a crashing trial is a failed trial with its reason
        import traceback

        return {**_spec_record(spec), "success": False, "failures": ["error"],
                "error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc(),
                "wall_s": time.perf_counter() - t_wall}


def _spec_record(spec: TrialSpec) -> dict[str, Any]:
    return {"index": spec.index, "robot": spec.robot, "family": spec.family,
            "perturbation": dict(spec.perturbation), "seed": spec.seed, "name": spec.name}


def _run_trial(spec: TrialSpec, t_wall: float) -> dict[str, Any]:
    import dp_model
    from dp_estimator import EstimatorConfig, VelocityEstimator
    from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
    from dp_model.robots import MAIN_TORQUE_LIMIT_NM, get_robot

    from .closed_loop import run_closed_loop

    ctrl_params = dp_model.load_params(spec.params_file) if spec.params_file else dp_model.load_shipped()
    plant_params, over = plant_setup(spec.perturbation, dp_model.load_shipped())
    pcfg = SimPlantConfig.from_yaml(robot=spec.robot, seed=spec.seed, **over)
    plant = SimPlant(pcfg, plant_params)
    est_over = {**({"params": spec.params_file} if spec.params_file else {}), **spec.estimator_overrides}
    est = VelocityEstimator(EstimatorConfig(**est_over))
    ctrl = build_controller(spec, ctrl_params)
    n = steps_for(pcfg, spec.duration_s)
    try:
        log = run_closed_loop(plant, ctrl, n * pcfg.period_s, est)
        record = ctrl.record()
        ident = next((a for a in record.adaptations if a.get("kind") == "startup"), None)
    finally:
        ctrl.close()
    robot = get_robot(spec.robot)
    err_end = _box_error(plant.x)[0]
    in_box = bool(np.all(err_end < np.array(BOX)))
    entered = np.all(_box_error(log.x_true) < np.array(BOX), axis=1) if len(log.t) else np.zeros(0, bool)
    max_main = float(np.abs(log.u[:, robot.active]).max()) if len(log.t) else 0.0
    passive_zero = bool(np.all(log.u[:, robot.passive] == 0.0))
    reached = plant.t >= spec.duration_s - 1e-9
    swing_ups = record.swing_ups      # a retry after a lost attempt is a second one
    failures = [name for name, ok in (
        ("final_state", in_box and reached), ("passive_torque", passive_zero),
        ("exception", plant.exception is None), ("torque_limit", max_main <= MAIN_TORQUE_LIMIT_NM + 1e-12))
        if not ok]
    return {
        **_spec_record(spec), "success": not failures, "failures": failures,
        "final_t_s": float(plant.t), "final_state": [float(v) for v in plant.x],
        "final_box_error": [float(v) for v in err_end],
        "entered_box": bool(entered.any()), "swing_ups": swing_ups,
        "stall_hedged_updates": record.stall_hedged_updates,
        "first_attempt": not failures and swing_ups == 1,
        "first_swing_up": first_swing_up(log.t, log.mode, record.transitions),
        "first_in_box_s": float(log.t[int(np.argmax(entered))]) if entered.any() else None,
        "exception": plant.exception, "max_abs_u_main_nm": max_main,
        "max_abs_u_passive_nm": float(np.abs(log.u[:, robot.passive]).max()) if len(log.t) else 0.0,
        "max_abs_dq_rad_s": float(np.abs(log.x_true[:, 2:]).max()) if len(log.t) else 0.0,
        "failed_solves": int((log.status != 0).sum()),
        "plant_overrides": over, "steps": int(len(log.t)), "wall_s": time.perf_counter() - t_wall,
        "startup": None if ident is None else {k: ident.get(k) for k in STARTUP_FIELDS},
    }


# ---------------------------------------------------------------- trials and runners


def _check_families(families: Sequence[str], what: str) -> None:
    """ValueError naming the names of ``families`` that are not in FAMILIES (``what`` they are)."""
    bad = sorted(set(families) - set(FAMILIES))
    if bad:
        raise ValueError(f"unknown {what} {bad} (known: {list(FAMILIES)})")


def nominal_knobs(families: Sequence[str]) -> set[str]:
    """The perturbation knobs (``draw_combined`` keys) of these families; ValueError on an
    unknown family."""
    _check_families(families, "family(ies) to leave nominal")
    knobs = {k for k, (f, _) in KNOBS.items() if f in families}
    return knobs | ({"jitter_start"} if "jitter" in families else set())


def make_specs(robots: list[str], families: list[str], quick: bool, seed: int, monte_carlo: int = 0,
               mc_seed: int = 7, mc_reading_age_s: float = 0.0, mc_nominal: Sequence[str] = (),
               **controller: Any) -> list[TrialSpec]:
    """Every trial of a run, in a fixed order (the results are sorted back into it).

    ``mc_reading_age_s`` > 0 gives each Monte Carlo plant a reading age ``reading_age_max_s`` ~
    U(0, it) from a stream of its own, so the other draws stay those of the same seed without it.
    ``mc_nominal`` (family names) drops those families' knobs from each Monte Carlo draw after
    it is drawn, so everything else stays that seed's.
    """
    drop = nominal_knobs(mc_nominal)
    specs: list[TrialSpec] = []
    for r_i, robot in enumerate(robots):
        for f in families:
            for v_i, (knob, value) in enumerate(family_grid(f, quick)):
                s = int(np.random.SeedSequence([seed, r_i, FAMILIES.index(f), v_i]).generate_state(1)[0])
                specs.append(TrialSpec(len(specs), robot, f, {knob: value}, s, **controller))
        rng = np.random.default_rng(np.random.SeedSequence([mc_seed, r_i, 1000]))
        age_rng = np.random.default_rng(np.random.SeedSequence([mc_seed, r_i, 2000]))
        for _ in range(monte_carlo):
            d = draw_combined(rng)
            s = int(rng.integers(2**31))
            if mc_reading_age_s > 0:
                d["reading_age_max_s"] = float(age_rng.uniform(0.0, mc_reading_age_s))
            d = {k: v for k, v in d.items() if k not in drop}
            specs.append(TrialSpec(len(specs), robot, "monte_carlo", d, s, **controller))
    return specs


def _pool_worker(spec: TrialSpec) -> dict[str, Any]:
    return run_trial(spec)


def run_trials(specs: list[TrialSpec], jobs: int = 1, scheduler: str = "", quiet: bool = False
               ) -> list[dict[str, Any]]:
    """Run ``specs`` inline (jobs 1), over local processes, or on a Dask scheduler; in spec order."""
    from tqdm import tqdm

    results: list[dict[str, Any]] = []
    bar = tqdm(total=len(specs), unit="trial", disable=quiet or None, desc="robustness")

    def done(r: dict[str, Any]) -> None:
        results.append(r)
        bar.set_postfix_str(f"ok {sum(x['success'] for x in results)}/{len(results)}")
        bar.update(1)

    try:
        if scheduler:
            from distributed import Client, as_completed

            with Client(scheduler) as client:
                futures = client.map(run_trial, specs, pure=False)
                for fut in as_completed(futures):
                    done(fut.result())
        elif jobs <= 1:
            for s in specs:
                done(run_trial(s))
        else:
            with mp.get_context("spawn").Pool(min(jobs, len(specs))) as pool:
                for r in pool.imap_unordered(_pool_worker, specs):
                    done(r)
    finally:
        bar.close()
    return sorted(results, key=lambda r: r["index"])


# ---------------------------------------------------------------- scores and outputs


def scores(results: list[dict[str, Any]], robot: str) -> dict[str, Any]:
    """Per-family share of successes, overall = mean of the families run, Monte Carlo share."""
    mine = [r for r in results if r["robot"] == robot]

    def share(rs: list[dict[str, Any]]) -> dict[str, Any]:
        ok = sum(bool(r["success"]) for r in rs)
        return {"score": ok / len(rs), "successes": ok, "trials": len(rs),
                "entered_box": sum(bool(r.get("entered_box")) for r in rs) / len(rs),
                "first_attempt": sum(bool(r.get("first_attempt")) for r in rs),
                "first_lost_with_stalls": sum(not r.get("first_attempt") and bool(
                    (r.get("first_swing_up") or {}).get("stalls")) for r in rs)}

    fam = {f: share(rs) for f in FAMILIES if (rs := [r for r in mine if r["family"] == f])}
    mc = [r for r in mine if r["family"] == "monte_carlo"]
    return {"families": fam,
            "overall": float(np.mean([v["score"] for v in fam.values()])) if fam else None,
            "monte_carlo": share(mc) if mc else None,
            "errors": [r["name"] + ": " + r["error"] for r in mine if "error" in r]}


def format_table(summary: dict[str, dict[str, Any]]) -> str:
    robots = list(summary)
    w = 20
    lines = ["Robustness benchmark (RealAIGym-style), 10-s swing-up trials from hanging at rest",
             f"success: true state at 10 s within {BOX} (rad, rad, rad/s, rad/s) of upright, passive "
             "torque identically 0, no platform exception, |main torque| <= 0.13 N m",
             f"{'family':<44}" + "".join(f"{r.capitalize():>{w}}" for r in robots)]

    def cell(s: dict[str, Any] | None) -> str:
        return "-" if not s else f"{s['score']:.3f} ({s['successes']}/{s['trials']})"

    def first(fam: dict[str, Any]) -> str:      # successes without a retry over a robot's grid
        n = sum(v["first_attempt"] for v in fam.values())
        return f"{n}/{sum(v['trials'] for v in fam.values())}" if fam else "-"

    for f in FAMILIES:
        if any(f in summary[r]["families"] for r in robots):
            lines.append(f"{FAMILY_TITLES[f]:<44}" + "".join(f"{cell(summary[r]['families'].get(f)):>{w}}"
                                                            for r in robots))
    if any(summary[r]["overall"] is not None for r in robots):
        n = {len(summary[r]["families"]) for r in robots}
        overall = ["-" if summary[r]["overall"] is None else f"{summary[r]['overall']:.3f}" for r in robots]
        lines.append(f"{'overall (mean of the ' + '/'.join(map(str, sorted(n))) + ' families)':<44}"
                     + "".join(f"{o:>{w}}" for o in overall))
        lines.append(f"{'RealAIGym criterion (box entered), mean':<44}" + "".join(
            f"{np.mean([v['entered_box'] for v in summary[r]['families'].values()]):>{w}.3f}"
            if summary[r]["families"] else f"{'-':>{w}}" for r in robots))
    if any(summary[r]["families"] for r in robots):
        lines.append(f"{'held at the first swing-up (no retry), trials':<44}"
                     + "".join(f"{first(summary[r]['families']):>{w}}" for r in robots))
    if any(summary[r]["monte_carlo"] for r in robots):
        lines.append(f"{'combined-perturbation Monte Carlo':<44}"
                     + "".join(f"{cell(summary[r]['monte_carlo']):>{w}}" for r in robots))
        lines.append(f"{'  of them held at the first swing-up':<44}" + "".join(
            f"{summary[r]['monte_carlo']['first_attempt']:>{w}d}" if summary[r]["monte_carlo"]
            else f"{'-':>{w}}" for r in robots))
        lines.append(f"{'  not held there, a stall in the first one':<44}" + "".join(
            f"{summary[r]['monte_carlo']['first_lost_with_stalls']:>{w}d}" if summary[r]["monte_carlo"]
            else f"{'-':>{w}}" for r in robots))
    for r in robots:
        for e in summary[r]["errors"]:
            lines.append(f"error: {e}")
    return "\n".join(lines)


def plot_results(results: list[dict[str, Any]], path: Path) -> Path | None:
    """Success against value, one panel per family (model: P1..P6 and friction panels)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    panels = [("model: P1..P6 factor", BASE_PARAMS, 1.0, "factor"),
              ("model: friction factor", ("friction",), 1.0, "factor (log)"),
              ("velocity noise", ("velocity_noise_rad_s",), 1.0, "sigma (rad/s)"),
              ("torque noise", ("torque_noise_nm",), 1e3, "sigma (mN m)"),
              ("torque response", ("torque_time_constant_s",), 1e3, "time constant (ms)"),
              ("measurement delay", ("measurement_delay_steps",), PERIOD_S * 1e3,
               "delay (ms, whole samples)"),
              ("hardware-velocity lag", ("velocity_lag_s",), 1e3, "lag (ms)"),
              ("sample-time jitter", ("jitter_scale",), 1.0, "scale of the cell-202 deviation")]
    grid = [r for r in results if r["family"] != "monte_carlo"]
    robots = sorted({r["robot"] for r in grid})
    if not grid:
        return None
    fig, axes = plt.subplots(2, 4, figsize=(16, 6.5), sharey=True)
    for ax, (title, knobs, unit, xlabel) in zip(axes.flat, panels, strict=True):
        for i, rb in enumerate(robots):
            pts: dict[float, list[bool]] = {}
            for r in grid:
                k = next(iter(r["perturbation"]))
                if r["robot"] == rb and k in knobs:
                    pts.setdefault(round(r["perturbation"][k] * unit, 9), []).append(bool(r["success"]))
            if pts:
                xs = sorted(pts)
                ax.plot(xs, [np.mean(pts[x]) for x in xs], "o-", color=f"C{i}", ms=4, lw=1, alpha=0.8,
                        label=f"{rb} ({np.mean([s for v in pts.values() for s in v]):.2f})")
        if "friction" in knobs:
            ax.set_xscale("log")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(xlabel, fontsize=9)
        ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
        if ax.get_lines():
            ax.legend(fontsize=7)
    for ax in axes[:, 0]:
        ax.set_ylabel("success (share)")
    fig.suptitle("Robustness: final state in the upright box at 10 s (share of trials per value)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def run_robustness(robots: list[str], out_dir: Path, families: list[str] | None = None, quick: bool = False,
                   seed: int = 0, jobs: int = 1, scheduler: str = "", monte_carlo: int = 0, mc_seed: int = 7,
                   quiet: bool = False, command: str = "", mc_reading_age_s: float = 0.0,
                   mc_nominal: Sequence[str] = (), **controller: Any) -> dict[str, Any]:
    """The API behind ``dp-bringup robustness``: run, score, write the outputs, return the summary."""
    families = list(FAMILIES if families is None else families)
    _check_families(families, "robustness family(ies)")
    if mc_nominal and monte_carlo <= 0:
        raise ValueError(f"families left nominal ({','.join(mc_nominal)}) apply to Monte Carlo "
                         "draws: give --monte-carlo N")
    specs = make_specs(robots, families, quick, seed, monte_carlo, mc_seed, mc_reading_age_s,
                       tuple(mc_nominal), **controller)
    where = f"Dask scheduler {scheduler}" if scheduler else f"{jobs} local process(es)"
    if not quiet:
        print(f"[robustness] {len(specs)} trials ({','.join(robots)}; {'quick' if quick else 'full'} grid, "
              f"{monte_carlo} Monte Carlo per robot) on {where}", flush=True)
    t0 = time.perf_counter()
    results = run_trials(specs, jobs, scheduler, quiet)
    wall = time.perf_counter() - t0
    summary = {r: scores(results, r) for r in robots}
    table = format_table(summary)
    out_dir.mkdir(parents=True, exist_ok=True)
    from .provenance import describe_machine, git_commit, machine

    doc = {"command": command, "commit": git_commit(), "machine": machine(),
           "grid": "quick" if quick else "full", "families": families, "seed": seed,
           "monte_carlo": monte_carlo, "mc_seed": mc_seed, "mc_reading_age_s": mc_reading_age_s,
           "mc_nominal": list(mc_nominal),
           "duration_s": DURATION_S, "box": BOX,
           "delay": "whole samples (SimPlant measurement_latency_steps)", "controller": dict(controller),
           "wall_s": wall, "scores": summary,
           "trials": [{k: v for k, v in r.items() if k != "traceback"} for r in results]}
    (out_dir / "robustness.json").write_text(json.dumps(doc, indent=1, default=float))
    if mc_nominal:
        table += ("\nMonte Carlo draws with these families left nominal (an ablation): "
                  + ", ".join(mc_nominal))
    report = table + (f"\n\ncommand: {command}\ncommit {git_commit()}; {describe_machine()}\n"
                      f"wall time: {wall:.0f} s ({where})\n")
    (out_dir / "report.txt").write_text(report)
    fig = plot_results(results, out_dir / "figure.png")
    if not quiet:
        print(report)
        print(f"[robustness] {out_dir / 'report.txt'}, {out_dir / 'robustness.json'}"
              + (f", {fig}" if fig else ""))
    return {"table": table, "scores": summary, "results": results, "wall_s": wall, "figure": fig}


# ---------------------------------------------------------------- CLI


def add_parser(sub: Any) -> None:
    p = sub.add_parser("robustness", help="RealAIGym-style robustness grid (10-s swing-ups, lock-step)")
    p.add_argument("--robot", required=True, help="acrobot, pendubot, or both comma-separated")
    p.add_argument("--families", default="all", help=f"comma-separated subset of {','.join(FAMILIES)}, "
                                                       "all, or none (Monte Carlo only)")
    p.add_argument("--quick", action="store_true", help="small grid (32 trials per robot)")
    p.add_argument("--monte-carlo", type=int, default=0, metavar="N",
                   help="N combined-perturbation trials per robot (all families drawn at once)")
    p.add_argument("--mc-seed", type=int, default=7, help="seed of the Monte Carlo draws")
    p.add_argument("--mc-reading-age-ms", type=float, default=0.0, metavar="A",
                   help="give each Monte Carlo plant a reading age of U(0, a) with a ~ U(0, A) ms "
                        "(decision 0048; 0: none, the draws as before)")
    p.add_argument("--mc-nominal", default="", metavar="FAMILIES",
                   help="comma-separated families left out of every Monte Carlo draw (plant "
                        "defaults), the rest of each draw as drawn: an ablation (compare with "
                        "robustness-diff --ablation)")
    p.add_argument("--seed", type=int, default=0, help="seed of the plants' noise")
    p.add_argument("--jobs", type=int, default=max(1, (os.cpu_count() or 2) - 1), help="local processes")
    p.add_argument("--scheduler", default="", metavar="ADDRESS",
                   help="run the trials on this Dask distributed scheduler (e.g. tcp://host:8786; "
                        "its workers need this project installed)")
    p.add_argument("--params", default="", help="controller model YAML (default: shipped cell203)")
    p.add_argument("--recovery", action=argparse.BooleanOptionalAction, default=True,
                   help="NMPC recovery (as dp-bringup sim)")
    p.add_argument("--adapt", action=argparse.BooleanOptionalAction, default=False,
                   help="with recovery: online identification and re-planning (as dp-bringup sim)")
    p.add_argument("--startup", action=argparse.BooleanOptionalAction, default=None,
                   help="identify the cell before the first swing-up (default: the robot file, on)")
    p.add_argument("--startup-overrides", default="{}", help="JSON object of StartupConfig fields")
    p.add_argument("--recovery-overrides", default="{}", help="JSON object of RecoveryConfig fields")
    p.add_argument("--nmpc", default="{}", help="JSON object of NmpcConfig fields")
    p.add_argument("--estimator", default="{}", help="JSON object of EstimatorConfig fields")
    p.add_argument("-o", "--output", default="", help="output folder (default runs/robustness_<time>)")
    p.add_argument("--quiet", action="store_true")


def _estimator_overrides(text: str) -> dict[str, Any]:
    """--estimator's JSON, checked against EstimatorConfig before any trial runs."""
    from dp_estimator import EstimatorConfig

    try:
        over = json.loads(text)
        EstimatorConfig(**over)
    except (TypeError, ValueError) as e:   # JSONDecodeError is a ValueError
        raise ValueError(f"--estimator {text!r}: {e}") from None
    return over


def robustness_main(a: argparse.Namespace, argv: list[str] | None = None) -> int:
    robots = [r.strip() for r in a.robot.split(",") if r.strip()]
    for r in robots:
        if r not in ("acrobot", "pendubot"):
            raise SystemExit(f"dp-bringup robustness: unknown robot {r!r}")
    fams = (list(FAMILIES) if a.families == "all" else [] if a.families == "none"
            else [f.strip() for f in a.families.split(",") if f.strip()])
    out = Path(a.output) if a.output else Path("runs") / f"robustness_{time.strftime('%Y%m%d-%H%M%S')}"
    cmd = " ".join(["dp-bringup", *map(shlex.quote, argv if argv is not None else sys.argv[1:])])
    try:
        res = run_robustness(robots, out, fams, a.quick, a.seed, a.jobs, a.scheduler, a.monte_carlo,
                             a.mc_seed, a.quiet, cmd, a.mc_reading_age_ms / 1e3,
                             [f.strip() for f in a.mc_nominal.split(",") if f.strip()],
                             params_file=a.params, recovery=a.recovery,
                             adapt=a.adapt,
                             startup=(json.loads(a.startup_overrides) or None) if a.startup is not False
                             else False,
                             recovery_overrides=json.loads(a.recovery_overrides),
                             nmpc_overrides=json.loads(a.nmpc),
                             estimator_overrides=_estimator_overrides(a.estimator))
    except ValueError as e:
        raise SystemExit(f"dp-bringup robustness: {e}") from None
    return 1 if any(res["scores"][r]["errors"] for r in robots) else 0


__all__ = ["FAMILIES", "TrialSpec", "draw_combined", "family_grid", "format_table", "make_specs",
           "nominal_knobs", "plant_setup", "run_robustness", "run_trial", "run_trials", "scores", "steps_for"]
