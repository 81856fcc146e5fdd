"""Fit time of the cell-202 identification and the validation table beside the authors' numbers.

Then how much the validation numbers depend on the parameters: the full-rollout RMSE at
``--draws`` log-normal perturbations (``--spread``, default 1 %) of our fit and of the
authors' parameters (percentiles, and the share of draws that beat the authors' four numbers),
and with ``--jackknife`` the leave-one-trajectory-out refits (each parameter's standard error,
the validation RMSE of each refit).

Usage: .venv/bin/python benchmarks/sysid_fit.py [--data DIR] [--out params.yaml] [--authors-14]
       [--link1-length M] [--spread 0.01] [--draws 500] [--jackknife [--jobs 2]]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from dp_model import load_shipped
from dp_sysid.bags import read_trajectory, write_trajectory
from dp_sysid.config import load_fit_config
from dp_sysid.fit import fit
from dp_sysid.npz import load_archive
from dp_sysid.objective import link1_length_m
from dp_sysid.recordings import cell_dir
from dp_sysid.uncertainty import jackknife, perturbed_rollout_rmse
from dp_sysid.validate import validate_trajectory

DATA = cell_dir(202)
VALID = ("free_03_free_q1=1.9", "exc_09_oid_hi_long_09")
#: The authors' 14 training sets leave out the aborted free_04 too (17 - 2 - 1; their 10,586
#: fitting transitions are exactly the other 14 sets'). We keep it (samples up to the abort);
#: ``--authors-14`` drops it to reproduce their split exactly.
ABORTED = "free_04_free_q1=2.4"
#: The authors' full-rollout RMSE (q1, q2) in degrees (data README, identified_params JSON).
AUTHORS_RMSE = {"free_03_free_q1=1.9": (4.015, 7.669), "exc_09_oid_hi_long_09": (2.659, 6.993)}


def _pct(v: np.ndarray) -> str:
    return "/".join(f"{x:.2f}" for x in np.nanpercentile(v, (10, 50, 90)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--out", help="also write the fitted parameter YAML here")
    ap.add_argument("--authors-14", action="store_true", help="drop the aborted free_04 from training")
    ap.add_argument("--stage1-only", action="store_true", help="the spec's 80-step fit alone (no stage 2)")
    ap.add_argument("--spread", type=float, default=0.01, help="log-normal perturbation SD (0: skip)")
    ap.add_argument("--draws", type=int, default=500)
    ap.add_argument("--jackknife", action="store_true", help="leave-one-trajectory-out refits")
    ap.add_argument("--jobs", type=int, default=2, help="--jackknife: parallel refits")
    ap.add_argument("--link1-length", type=float, help="link-1 length prior, m (default: the "
                    "shipped config's 0.05; 0: none)")
    args = ap.parse_args()
    data = Path(args.data)
    authors = load_shipped("cell202")       # the authors' fit, shipped (provenance in the file)
    with tempfile.TemporaryDirectory() as tmp:
        for f in sorted(data.glob("system_id_data_202_*.npz")):
            for tr in load_archive(f):
                write_trajectory(Path(tmp) / tr.name, tr)
        bags = sorted(Path(tmp).iterdir())
        skip = set(VALID) | ({ABORTED} if args.authors_14 else set())
        train = [read_trajectory(b) for b in bags if b.name not in skip]
        valid = [read_trajectory(b) for b in bags if b.name in VALID]
    cfg = load_fit_config(print_level=0, **({"refine_window_steps": 0} if args.stage1_only else {}))
    if args.link1_length is not None:
        cfg = replace(cfg, link1_length_m=args.link1_length or None)
    t0 = time.perf_counter()
    res = fit(train, load_shipped("cell203"), cfg, progress=False)
    wall = time.perf_counter() - t0
    print(f"fit: {len(train)} bags, {res.n_transitions} transitions fitted, {wall:.1f} s wall "
          f"({res.solver}: {res.status}, {res.iterations} iterations), cost {res.cost_init:.4g} -> "
          f"{res.cost:.4g}")
    sel = res.selected
    print(f"selected: start '{sel['start']}', stage {sel['stage']} of {sel['n_candidates']} candidates by "
          f"{sel['criterion']} (training score {sel['train_rollout_score_deg']:.3f} deg; "
          f"compiled {sel['compiled']})")
    for h in res.history:
        print(f"  stage {h['stage']} from {h['start']}: {h['solver']} {h['status']}, "
              f"{h['iterations']} it, 80-step cost {h.get('cost', float('nan')):.4f}, training score "
              f"{h.get('train_rollout_score_deg', float('nan')):.3f} deg")
    prior = cfg.link1_prior()
    print(f"link-1 length g P2 / P5 = {1e3 * link1_length_m(res.params.to_vector()):.2f} mm "
          f"({f'prior {prior}' if prior else 'no prior'})")
    print(f"normalised Fisher condition number {res.fisher['normalized_condition_number']:.3g}, weak: "
          f"{', '.join(res.fisher['weak_parameters']) or 'none'}")
    print("parameters: " + ", ".join(f"{n}={v:.4e}" for n, v in res.params.values().items()))
    print(f"\n{'validation set':26s} {'ours q1/q2 deg':>18s} {'authors q1/q2 deg':>19s} "
          f"{'nominal(203) q1/q2':>20s}  beats authors")
    nominal = load_shipped("cell203")
    for tr in valid:
        ours = validate_trajectory(tr, res.params).rollout_rmse_deg
        auth = validate_trajectory(tr, authors).rollout_rmse_deg
        assert np.allclose(auth, AUTHORS_RMSE[tr.name], atol=6e-4), (tr.name, auth)  # same metric
        nom = validate_trajectory(tr, nominal).rollout_rmse_deg
        ok = "yes" if ours[0] <= auth[0] and ours[1] <= auth[1] else "no"
        print(f"{tr.name:26s} {ours[0]:8.3f} / {ours[1]:6.3f} {auth[0]:9.3f} / {auth[1]:6.3f} "
              f"{nom[0]:10.3f} / {nom[1]:6.3f}   {ok}")
    want = np.array([AUTHORS_RMSE[tr.name] for tr in valid])          # (2 sets, 2 joints)
    if args.spread > 0:
        print(f"\nfull-rollout RMSE at parameters x exp(N(0, {args.spread:g}^2)), {args.draws} draws "
              "(p10 / p50 / p90, deg); 'beat' = share of draws at or below the authors' numbers on "
              "all four")
        for label, p in (("ours", res.params), ("authors", authors)):
            vals = perturbed_rollout_rmse(valid, p, args.spread, args.draws, seed=0)
            ok = np.all(vals <= want[None], axis=(1, 2))
            cells = "   ".join(f"{tr.name[:14]} q1 {_pct(vals[:, j, 0])} q2 {_pct(vals[:, j, 1])}"
                               for j, tr in enumerate(valid))
            print(f"  {label:8s} {cells}   beat {100 * ok.mean():.1f} %")
    if args.jackknife:
        jk = jackknife(train, load_shipped("cell203"), cfg, jobs=args.jobs, progress=False)
        rel = jk.to_json(res.params)["relative_se"]
        print(f"\njackknife: {len(train)} leave-one-out refits, {jk.fit_time_s:.1f} s wall with "
              f"{args.jobs} job(s); standard error relative to the fit: " + ", ".join(
                  f"{n} {100 * r:.1f} %" for n, r in rel.items() if r is not None))
        vals = jk.rollout_rmse(valid)
        for name, v in zip(jk.left_out, vals, strict=True):
            print(f"  without {name:26s} " + "   ".join(
                f"{tr.name[:14]} {v[j, 0]:6.2f} / {v[j, 1]:6.2f}" for j, tr in enumerate(valid)))
        ok = np.all(vals <= want[None], axis=(1, 2))
        print(f"  refits at or below the authors' four numbers: {int(ok.sum())} of {len(ok)}; "
              "median " + "   ".join(f"{tr.name[:14]} {np.median(vals[:, j, 0]):.2f} / "
                                     f"{np.median(vals[:, j, 1]):.2f}" for j, tr in enumerate(valid)))
    if args.out:
        from dp_model import save_params

        save_params(args.out, res.params, {"cell": 202, "fit_time_s": wall, "fisher": res.fisher,
                                           "selection": res.selected})


if __name__ == "__main__":
    main()
