"""Fit time of the cell-202 identification and the validation table beside the authors' numbers.

Usage: .venv/bin/python benchmarks/sysid_fit.py [--data DIR] [--out params.yaml]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from dp_model import PARAM_NAMES, BaseParams, load_shipped
from dp_sysid.bags import read_trajectory, write_trajectory
from dp_sysid.config import load_fit_config
from dp_sysid.fit import fit
from dp_sysid.npz import load_archive
from dp_sysid.validate import validate_trajectory

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "cloudpendulum" / "cell202"
VALID = ("free_03_free_q1=1.9", "exc_09_oid_hi_long_09")
#: The authors' 14 training sets leave out the aborted free_04 too (17 - 2 - 1; their 10,586
#: fitting transitions are exactly the other 14 sets'). We keep it (samples up to the abort);
#: ``--authors-14`` drops it to reproduce their split exactly.
ABORTED = "free_04_free_q1=2.4"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--out", help="also write the fitted parameter YAML here")
    ap.add_argument("--authors-14", action="store_true", help="drop the aborted free_04 from training")
    ap.add_argument("--stage1-only", action="store_true", help="the spec's 80-step fit alone (no stage 2)")
    args = ap.parse_args()
    data = Path(args.data)
    authors_doc = json.loads(next(data.glob("identified_params_202_fit_*.json")).read_text())
    authors = BaseParams(**{n: authors_doc[n] for n in PARAM_NAMES})
    with tempfile.TemporaryDirectory() as tmp:
        for f in sorted(data.glob("system_id_data_202_*.npz")):
            for tr in load_archive(f):
                write_trajectory(Path(tmp) / tr.name, tr)
        bags = sorted(Path(tmp).iterdir())
        skip = set(VALID) | ({ABORTED} if args.authors_14 else set())
        train = [read_trajectory(b) for b in bags if b.name not in skip]
        valid = [read_trajectory(b) for b in bags if b.name in VALID]
    cfg = load_fit_config(print_level=0, **({"refine_window_steps": 0} if args.stage1_only else {}))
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
    print(f"normalised Fisher condition number {res.fisher['normalized_condition_number']:.3g}, weak: "
          f"{', '.join(res.fisher['weak_parameters']) or 'none'}")
    print("parameters: " + ", ".join(f"{n}={v:.4e}" for n, v in res.params.values().items()))
    print(f"\n{'validation set':26s} {'ours q1/q2 deg':>18s} {'authors q1/q2 deg':>19s} "
          f"{'nominal(203) q1/q2':>20s}  beats authors")
    nominal = load_shipped("cell203")
    for tr in valid:
        ours = validate_trajectory(tr, res.params).rollout_rmse_deg
        auth = validate_trajectory(tr, authors).rollout_rmse_deg
        nom = validate_trajectory(tr, nominal).rollout_rmse_deg
        ok = "yes" if ours[0] <= auth[0] and ours[1] <= auth[1] else "no"
        print(f"{tr.name:26s} {ours[0]:8.3f} / {ours[1]:6.3f} {auth[0]:9.3f} / {auth[1]:6.3f} "
              f"{nom[0]:10.3f} / {nom[1]:6.3f}   {ok}")
    if args.out:
        from dp_model import save_params

        save_params(args.out, res.params, {"cell": 202, "fit_time_s": wall, "fisher": res.fisher,
                                           "selection": res.selected})


if __name__ == "__main__":
    main()
