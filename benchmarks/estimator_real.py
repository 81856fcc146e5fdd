"""Velocity error p95 of raw hardware velocity, the spec's filter and the default estimator on
the cell-202 recordings, with leave-one-recording-out tuning.

Usage: ``python benchmarks/estimator_real.py [DATA_DIR] [--params cell203|PATH] [--no-loo]
       [--estimator JSON] [--joint]``
       ``python benchmarks/estimator_real.py --sim-grid [--robot acrobot] [--estimator JSON]``

Rows: every free swing and chirp (open loop) and every closed-loop run ``ctrlrun_*.npz`` of
``DATA_DIR`` (never copied into the repo). Columns: p95 of |dq - dq_ref| pooled over samples
and joints, and the same over fast motion (|dq_ref| > 10 rad/s; '-' where there is none), of
the raw hardware velocity, the spec's filter (``method="seed"``; on a closed-loop run also the
recorded one, ``dq_f_hist``), the shipped default ``EstimatorConfig()`` and the leave-one-out
estimator (``dp_estimator.tuning``: settings chosen on the *other* open-loop recordings; the
closed-loop runs are never used for tuning). dq_ref is the zero-phase derivative of the
recorded positions (``dp_estimator.evaluation.reference_velocity``: 30-Hz Butterworth,
``filtfilt``). Under each row: the judged (LOO) estimator's p95 over the raw one's, with a
90 % moving-block bootstrap interval (0.25-s blocks, ``evaluation.p95_ratio_interval``): a
ratio whose interval spans 1 is a ranking the p95's sampling noise could flip; and the same over
the open-loop recordings' samples together. The leave-one-out search replays every open-loop
recording with each of the kinematic candidates (``tuning.search_grid``) at once, then the
Kalman part's acceleration noise (``--joint``: both together, each acceleration noise's Kalman
output fused with every kinematic candidate; 16 times longer), after step 0: the SD of a
reading's age by maximum likelihood of the kinematic filter's innovations (``tuning.age_sd_ml``,
about 25 s). For ``method: kalman`` (the default, decision 0064) the search is over the Kalman
filter's (``sigma_acc_rad_s2``, ``sigma_acc_fast_factor``) instead (``tuning.KALMAN_SCHEDULE_GRID``),
with step 0's age SD as its ``sigma_age_s``; the kinematic filter is not used.
``--estimator JSON``: EstimatorConfig overrides of the default (for example the lag regression
of decision 0054 on the fused estimator it was measured with: ``--estimator '{"method": "fused",
"sigma_acc_fast_factor": 1, "sigma_age_s": 0, "lag_source": "regression"}' --joint``, about 6
minutes).

``--sim-grid``: simulated instead of recorded: the robot's first swing-up against SimPlant
(default realism, seed 0) for every true hardware-velocity lag of ``SIM_LAGS_S`` and every
torque timing of ``TORQUE_SHIFTS`` (the estimator gets the torque of the step before (-1) or
after (+1) the one applied), with the default estimator; prints the velocity error p95 against
the true velocity and the final error from upright.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dp_estimator import EstimatorConfig, VelocityEstimator  # noqa: E402
from dp_estimator.evaluation import (  # noqa: E402
    FAST_RAD_S,
    SKIP_SAMPLES,
    iter_recordings,
    p95_ratio_interval,
    replay,
    velocity_p95,
)
from dp_estimator.tuning import (  # noqa: E402
    CANDIDATE_FIELDS,
    KALMAN_ACC_GRID,
    KALMAN_SCHEDULE_GRID,
    Scores,
    age_loglik,
    age_sd_ml,
    candidate_config,
    choose,
    grid_velocities,
    kalman_acc_scores,
    kalman_schedule_scores,
    search_grid,
)
from dp_sysid.recordings import cell_dir  # noqa: E402

DEFAULT_DATA = cell_dir(202)


def _p95s(dq: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    return velocity_p95(dq, ref), velocity_p95(dq, ref, fast_rad_s=FAST_RAD_S)


def _f(x: float) -> str:
    return f"{x:6.3f}" if math.isfinite(x) else f"{'-':>6s}"


SIM_LAGS_S = (0.0, 0.002, 0.003, 0.004, 0.006)
TORQUE_SHIFTS = (-1, 0, 1)


class _LastCommand:
    """Controller wrapper that remembers its last command (the torque of the next step)."""

    def __init__(self, ctrl) -> None:
        self.ctrl, self.u = ctrl, np.zeros(2)

    def step(self, t, x):
        self.u, info = self.ctrl.step(t, x)
        return self.u, info


class TorqueShifted:
    """Estimator wrapper passing the torque ``shift`` steps off: -1 the one applied a step
    earlier, +1 the one applied during the coming step (``commands.u``, one period of command
    latency), 0 unchanged."""

    def __init__(self, est: VelocityEstimator, shift: int, commands: _LastCommand) -> None:
        self.est, self.shift, self.commands = est, shift, commands
        self._prev = np.zeros(2)

    def update(self, t, q, dq, tau=None):
        given = np.zeros(2) if tau is None else np.asarray(tau, dtype=float)
        use = {0: given, -1: self._prev, 1: self.commands.u}[self.shift]
        self._prev = given.copy()
        return self.est.update(t, q, dq, use)


def sim_swing_up(robot: str, lag_s: float, shift: int = 0, config: EstimatorConfig | None = None,
                 seed: int = 0) -> dict:
    """One first swing-up (reference length + its hold) at true lag ``lag_s`` and torque timing
    ``shift``: velocity error p95 vs the truth (rad/s, both joints) and the final error (rad)."""
    import dp_model
    from dp_bringup.closed_loop import run_closed_loop
    from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
    from dp_nmpc import RtiController, load_config
    from dp_reference.reference_file import load_shipped_reference

    params = dp_model.load_shipped()
    ref = load_shipped_reference(robot, "compliant", params)
    ctrl = _LastCommand(RtiController(params, ref.X, ref.U, ref.dt, load_config(robot, "compliant")))
    plant = SimPlant(SimPlantConfig.from_yaml(robot=robot, seed=seed, velocity_lag_s=lag_s), params)
    est = TorqueShifted(VelocityEstimator(config or EstimatorConfig()), shift, ctrl)
    log = run_closed_loop(plant, ctrl, ref.X.shape[1] * ref.dt, est)
    e1, e2 = log.final_error()
    err = np.abs(log.x_est[5:, 2:] - log.x_true[5:, 2:])
    return {"lag_s": lag_s, "shift": shift, "p95": float(np.percentile(err, 95)),
            "exception": log.exception, "final_error": (e1, e2),
            "upright": log.exception is None and e1 < 0.05 and e2 < 0.05}


def sim_grid_main(robot: str, config: EstimatorConfig | None = None) -> int:
    print(f"{robot}: first swing-up, default estimator, true lag x torque timing")
    print(f"{'lag ms':>7s} {'shift':>5s} {'p95 rad/s':>9s} {'final |e1|,|e2| rad':>20s}  upright")
    ok = 0
    rows = [(lag, sh) for lag in SIM_LAGS_S for sh in TORQUE_SHIFTS]
    for lag, sh in rows:
        r = sim_swing_up(robot, lag, sh, config)
        ok += r["upright"]
        e1, e2 = r["final_error"]
        print(f"{lag * 1e3:7.1f} {sh:+5d} {r['p95']:9.3f} {e1:9.4f},{e2:9.4f}"
              f"  {'yes' if r['upright'] else 'NO ' + str(r['exception'] or '')}", flush=True)
    print(f"upright after the first swing-up in {ok} of {len(rows)}")
    print("velocity error p95 (rad/s), the same estimator with an assumed (fixed) lag against the "
          "true lag; last row: as configured")
    print(f"{'assumed':>9s} " + " ".join(f"{lag * 1e3:5.1f}ms" for lag in SIM_LAGS_S))
    fixed = dict(estimate_lag=False, kin_sigma_lag0_s=0.0, kin_lag_rate=0.0, lag_source="filter")
    for assumed in SIM_LAGS_S:
        cfg = replace(config or EstimatorConfig(), hw_lag_s=assumed, kin_hw_lag_s=assumed, **fixed)
        cells = [sim_swing_up(robot, lag, 0, cfg)["p95"] for lag in SIM_LAGS_S]
        print(f"{assumed * 1e3:7.1f}ms " + " ".join(f"{c:7.3f}" for c in cells), flush=True)
    cells = [sim_swing_up(robot, lag, 0, config)["p95"] for lag in SIM_LAGS_S]
    print(f"{'default':>9s} " + " ".join(f"{c:7.3f}" for c in cells))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="?", default=str(DEFAULT_DATA))
    ap.add_argument("--params", default=None, help="model of the Kalman filter (default: config)")
    ap.add_argument("--no-loo", action="store_true", help="skip the leave-one-out search")
    ap.add_argument("--sim-grid", action="store_true", help="simulated lag x torque-timing grid")
    ap.add_argument("--robot", default="acrobot", help="robot of --sim-grid")
    ap.add_argument("--estimator", type=json.loads, default={},
                    help="JSON object of EstimatorConfig overrides for the default column (and "
                         "the --sim-grid default row), e.g. '{\"lag_source\": \"regression\"}'")
    ap.add_argument("--joint", action="store_true",
                    help="search the kinematic settings and the Kalman acceleration noise jointly "
                         "(16 x longer; decision 0054)")
    a = ap.parse_args(argv)
    if a.sim_grid:
        return sim_grid_main(a.robot, EstimatorConfig(**a.estimator))
    if not Path(a.data).is_dir():
        print(f"data folder not found: {a.data}")
        return 2
    base = replace(EstimatorConfig(**a.estimator), **({"params": a.params} if a.params else {}))
    seed = EstimatorConfig(method="seed")
    recs = list(iter_recordings(a.data, closed_loop=True))
    open_loop = [(r, ref) for r, ref in recs if not r.closed_loop]
    loo_cfg: dict[str, EstimatorConfig] = {}      # recording -> the settings it is scored with
    if not a.no_loo:
        n_ol = len(open_loop)
        ll = age_loglik([r for r, _ in open_loop], base)
        age_all, ml_all = age_sd_ml(ll)
        age_fold = [age_sd_ml(ll, rows=[j for j in range(n_ol) if j != i])[0] for i in range(n_ol)]
        print(f"reading-age SD (step 0, maximum likelihood, all open-loop recordings): "
              f"{age_all * 1e3:g} ms (ML candidate {ml_all}: kin_sigma_jerk, kin_sigma_q_rad, "
              f"kin_sigma_age_s); leave-one-out: {[round(f * 1e3, 3) for f in age_fold]} ms; "
              f"default {base.kin_sigma_age_s * 1e3:g} ms")
        kalman_only = base.method == "kalman"

        def aged_config(sa: float) -> EstimatorConfig:
            """base with step 0's age SD: the kinematic filter's, and the Kalman filter's where
            it reads an age at all (sigma_age_s 0: the fused estimator as before decision 0064)."""
            return replace(base, kin_sigma_age_s=sa, sigma_age_s=sa if base.sigma_age_s > 0 else 0.0)
        # steps 1-4 once per age SD a fold (or all recordings) measured; --joint: the kinematic
        # settings and the Kalman part's acceleration noise searched together (each acceleration
        # noise's Kalman velocities fused with every kinematic candidate), for a base whose two
        # steps have no fixed point (decision 0054); method "kalman": its own white acceleration
        # and speed schedule (KALMAN_SCHEDULE_GRID), the kinematic filter unused
        grid = search_grid(base)
        n_kin = len(grid)
        accs = KALMAN_ACC_GRID if a.joint else (base.sigma_acc_rad_s2,)
        acc_scores: dict[float, list[Scores]] = {}
        scores: dict[float, list[Scores]] = {}
        for sa in sorted({age_all, *age_fold}):
            tuned = aged_config(sa)
            if kalman_only:
                scores[sa] = kalman_schedule_scores(open_loop, tuned)
                print(f"  searched the Kalman schedule (age SD {sa * 1e3:g} ms)", file=sys.stderr,
                      flush=True)
                continue
            if not a.joint:
                acc_scores[sa] = kalman_acc_scores(open_loop, tuned)
            scores[sa] = []
            for r, ref in open_loop:
                pooled, fast = [], []
                for acc in accs:
                    dq_kal = (replay(VelocityEstimator(replace(tuned, method="kalman",
                                                               sigma_acc_rad_s2=acc)), r)[1]
                              if base.method == "fused" else None)
                    v = grid_velocities(r.t, r.q, r.dq, grid, tuned, dq_kal)
                    pooled += [velocity_p95(vc, ref) for vc in v]
                    fast += [velocity_p95(vc, ref, fast_rad_s=FAST_RAD_S) for vc in v]
                scores[sa].append(Scores(r.name, np.array(pooled), np.array(fast), *_p95s(r.dq, ref)))
                print(f"  searched {r.name} (age SD {sa * 1e3:g} ms)", file=sys.stderr, flush=True)

        def chosen(sa: float, rows: list[int]) -> EstimatorConfig:
            k = choose([scores[sa][j] for j in rows])
            aged = aged_config(sa)
            if kalman_only:
                acc, factor = KALMAN_SCHEDULE_GRID[k]
                return replace(aged, sigma_acc_rad_s2=acc, sigma_acc_fast_factor=factor)
            acc = (KALMAN_ACC_GRID[k // n_kin] if a.joint
                   else KALMAN_ACC_GRID[choose([acc_scores[sa][j] for j in rows])])
            return replace(candidate_config(grid[k % n_kin], aged), sigma_acc_rad_s2=acc)

        for i, (r, _) in enumerate(open_loop):
            loo_cfg[r.name] = chosen(age_fold[i], [j for j in range(n_ol) if j != i])
        best = chosen(age_all, list(range(n_ol)))
        for r, _ in recs:
            loo_cfg.setdefault(r.name, best)
        print("choice on all open-loop recordings (scores the closed-loop runs): "
              + ("" if kalman_only else "kinematic " + ", ".join(
                  f"{f} {getattr(best, f)}" for f in (*CANDIDATE_FIELDS, "kin_sigma_age_s")) + "; ")
              + f"Kalman sigma_acc_rad_s2 {best.sigma_acc_rad_s2}, sigma_acc_fast_factor "
              f"{best.sigma_acc_fast_factor:g}, sigma_age_s {best.sigma_age_s:g}")
        if best != base:
            print("  NOTE: the shipped EstimatorConfig() (with --estimator) is not this choice")
    print(f"default: {base.method} (model {base.params}); p95 in rad/s, pooled / fast "
          f"(|dq_ref| > {FAST_RAD_S:g} rad/s)")
    cols = ["raw hw", "spec", "default"] + ([] if a.no_loo else ["LOO"])
    print(f"{'recording':58s} {'n':>5s} " + " ".join(f"{c:>13s}" for c in cols) + "  wins")
    wins = 0
    sure = {"pooled": [0, 0, 0], "fast": [0, 0, 0]}     # interval below 1 / across 1 / above 1
    together: tuple[list, list, list, list] = ([], [], [], [])   # open loop: t, judged, raw, ref
    for r, ref in recs:
        dq_base = replay(VelocityEstimator(base), r)[1]
        cfg = base if a.no_loo else loo_cfg[r.name]
        dq_judged = dq_base if cfg == base else replay(VelocityEstimator(cfg), r)[1]
        row = [_p95s(r.dq, ref), _p95s(replay(VelocityEstimator(seed), r)[1], ref),
               _p95s(dq_base, ref)]
        if not a.no_loo:
            row.append(_p95s(dq_judged, ref))
        judged = row[-1]
        ok = all(judged[i] < min(row[0][i], row[1][i]) for i in range(2) if math.isfinite(row[0][i]))
        wins += ok
        print(f"{r.name[-58:]:58s} {r.t.size:5d} "
              + " ".join(f"{_f(p)}/{_f(f)}" for p, f in row) + f"  {'yes' if ok else 'NO'}")
        if r.dq_recorded is not None:
            print(f"{'  (recorded spec filter, dq_f_hist)':58s} {'':5s} {'':13s} "
                  + "/".join(_f(x) for x in _p95s(r.dq_recorded, ref)))
        if not r.closed_loop:      # trimmed as the p95 trims, on one time axis
            t0 = together[0][-1][-1] + 1.0 if together[0] else 0.0
            for acc, v in zip(together, (r.t - r.t[0] + t0, dq_judged, r.dq, ref), strict=True):
                acc.append(v[SKIP_SAMPLES:-SKIP_SAMPLES])
        # the ranking against raw, with the p95's own sampling noise (block bootstrap)
        parts = []
        for label, fast in (("pooled", None), ("fast", FAST_RAD_S)):
            ratio, lo, hi = p95_ratio_interval(dq_judged, r.dq, ref, r.t, fast_rad_s=fast)
            if math.isfinite(ratio):
                sure[label][0 if hi < 1.0 else 2 if lo > 1.0 else 1] += 1
                parts.append(f"{label} {ratio:.3f} [{lo:.3f}, {hi:.3f}]")
        print(f"{'  judged / raw p95, 90 % block-bootstrap interval:':58s} {'':5s} " + "  ".join(parts))
    print(f"{'LOO' if not a.no_loo else 'default'} below raw and spec filter (pooled and fast) on "
          f"{wins} of {len(recs)} recordings")
    t_all, judged_all, raw_all, ref_all = (np.concatenate(v) for v in together)
    parts = []
    for label, fast in (("pooled", None), ("fast", FAST_RAD_S)):
        ratio, lo, hi = p95_ratio_interval(judged_all, raw_all, ref_all, t_all, fast_rad_s=fast, skip=0)
        parts.append(f"{label} {ratio:.3f} [{lo:.3f}, {hi:.3f}]")
    print(f"  the {len(together[0])} open-loop recordings' samples together, judged / raw p95: "
          + "  ".join(parts))
    for label, (below, across, above) in sure.items():
        print(f"  {label} p95 against raw (90 % interval of the ratio, 0.25-s blocks): wholly below 1 "
              f"on {below}, across 1 on {across}, wholly above 1 on {above}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
