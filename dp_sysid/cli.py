"""``dp-sysid``: import archives to bags, design/run excitations, fit and validate parameters."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, replace
from pathlib import Path

from dp_model import (
    PARAM_NAMES,
    BaseParams,
    ParamsError,
    load_params,
    load_shipped,
    save_params,
    validate_values,
)

from .bags import read_trajectory, write_trajectory
from .config import load_fit_config
from .objective import link1_length_m
from .trajectory import SysidError
from .uncertainty import MIN_JACKKNIFE_TRAJECTORIES


def expand_bags(paths: list[str]) -> list[Path]:
    """Bag folders; a folder of bag folders (no metadata.yaml of its own) expands, sorted."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir() and not (p / "metadata.yaml").exists():
            subs = sorted(d for d in p.iterdir() if (d / "metadata.yaml").exists())
            if not subs:
                raise SysidError(f"{p}: neither a bag (metadata.yaml) nor a folder of bags")
            out += subs
        else:
            out.append(p)
    return out


def _cmd_import(args: argparse.Namespace) -> int:
    from .npz import is_ctrlrun, load_archive, write_ctrlrun_bag

    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    for f in args.files:
        if is_ctrlrun(f):            # a closed-loop run: one bag with its effort convention
            bag, tr = write_ctrlrun_bag(out / Path(f).stem, f, args.storage)
            print(f"{bag}: {tr.n_samples} samples, {tr.duration_s:.2f} s (closed loop)")
            continue
        for tr in load_archive(f):
            bag = write_trajectory(out / tr.name, tr, storage=args.storage)
            flag = " (aborted)" if tr.aborted else ""
            print(f"{bag}: {tr.n_samples} samples, {tr.duration_s:.2f} s{flag}")
    return 0


def load_init(path: str) -> BaseParams:
    """Initial parameters: a parameter YAML, or a JSON object with the 12 values at top level
    (e.g. the CloudPendulum ``identified_params_*.json``)."""
    if str(path).endswith(".json"):
        try:
            doc = json.loads(Path(path).read_text())
        except (OSError, ValueError) as e:
            raise ParamsError(f"{path}: cannot read parameter JSON: {e}") from None
        if not isinstance(doc, dict):
            raise ParamsError(f"{path}: expected a JSON object with the 12 parameters")
        return BaseParams(**validate_values({n: doc.get(n) for n in PARAM_NAMES if n in doc}, path))
    return load_params(path)


def _cmd_fit(args: argparse.Namespace) -> int:
    from .fit import fit
    from .validate import pooled_one_step, validate_trajectory

    cfg = load_fit_config(args.config, window_steps=args.window_steps, solver=args.solver,
                          starts=args.starts, max_iter=args.max_iter,
                          print_level=0 if args.quiet else None)
    if args.link1_length is not None:
        if not (args.link1_length >= 0):
            raise SysidError(f"--link1-length must be >= 0 m (0: no prior), got {args.link1_length}")
        cfg = replace(cfg, link1_length_m=args.link1_length or None)
    valid_bags = expand_bags(args.valid or [])
    # A bag given for validation is never fitted, also when the training list names it too
    # (``fit bags/* --valid bags/free_03_*``).
    held_out = {b.resolve() for b in valid_bags}
    given = expand_bags(args.bags)
    train_bags = [b for b in given if b.resolve() not in held_out]
    if not train_bags:
        raise SysidError("fit: no training bag left: every bag given is also a --valid bag")
    n_dropped = len(given) - len(train_bags)
    if n_dropped:
        print(f"{n_dropped} bag(s) given for training and --valid: validation only", file=sys.stderr)
    train = [read_trajectory(b, min_transitions=1) for b in train_bags]
    valid = [read_trajectory(b, min_transitions=1) for b in valid_bags]
    if args.jackknife and len(train) < MIN_JACKKNIFE_TRAJECTORIES:       # before the long fit
        raise SysidError(f"--jackknife needs at least {MIN_JACKKNIFE_TRAJECTORIES} training bags "
                         f"(one is left out per refit), got {len(train)}")
    if args.jobs < 1:
        raise SysidError(f"--jobs must be >= 1, got {args.jobs}")
    inits = [load_init(f) for f in args.params_init] if args.params_init else [load_shipped("cell203")]
    init_src = list(args.params_init) if args.params_init else ["cell203 (shipped)"]
    print(f"fitting {len(train)} bags ({sum(t.n_transitions for t in train)} transitions), "
          f"start(s) {', '.join(init_src)}", file=sys.stderr)
    res = fit(train, inits[0], cfg, progress=not args.quiet, extra_inits=inits[1:])
    prov: dict = {
        "method": f"stage 1: {cfg.window_steps}-step re-anchored RK4 simulation-error minimisation "
                  f"over the measured steps (steps > {cfg.max_substep_s * 1e3:g} ms split into RK4 "
                  f"substeps), IPOPT with Gauss-Newton Hessian, trf fallback; stage 2: "
                  + (f"{cfg.refine_window_steps}-step windows ({cfg.refine_objective}, "
                     f"{cfg.refine_weighting} weighting) from the stage-1 result with each of "
                     f"{', '.join(cfg.refine_solvers)}; candidate selection: {cfg.select}"
                     if cfg.refine_window_steps else "off")
                  + (f"; prior l1 = g P2 / P5 = {cfg.link1_length_m:g} +- {cfg.link1_length_sd_m:g} m "
                     "in both stages" if cfg.link1_length_m else "; no prior"),
        "selection": res.selected,
        "solver": res.solver, "solver_status": res.status, "iterations": res.iterations,
        "fit_time_s": round(res.fit_time_s, 3), "cost": res.cost, "cost_init": res.cost_init,
        "n_transitions_fitted": res.n_transitions,
        "split": {"train": [t.name for t in train], "valid": [t.name for t in valid]},
        "bags": [str(b) for b in train_bags], "transitions": res.counts,
        "aborted_bags": [t.name for t in train if t.aborted],
        "aborted_handling": "aborted trajectories are fitted with the samples recorded up to the "
                            "abort (bags stop there or carry abort_t; later samples are dropped)",
        "init": [{"source": src, "sha256": p.sha256()} for src, p in zip(init_src, inits, strict=True)],
        "train_rollout_rmse_deg": res.train_rollout_rmse_deg,
        "link1_length": {"fitted_m": link1_length_m(res.params.to_vector()),
                         "prior_m": cfg.link1_length_m,
                         "prior_sd_m": cfg.link1_length_sd_m if cfg.link1_length_m else None,
                         "note": "l1 = g P2 / P5 (g = 9.81 m/s^2); the prior is one residual "
                                 "(l1 - prior_m) / prior_sd_m in both stages"},
        "fisher": res.fisher, "config": asdict(cfg), "history": res.history,
    }
    if args.cell is not None:
        prov["cell"] = args.cell
    if valid:
        prov["validation"] = {v.name: {k: val for k, val in validate_trajectory(v, res.params)
                                       .to_json().items() if k != "bag"} for v in valid}
    prov["one_step_train"] = pooled_one_step(train, res.params)
    jk = None
    if args.jackknife:
        from .uncertainty import jackknife, percentiles

        print(f"jackknife: {len(train)} refits, {args.jobs} job(s)", file=sys.stderr)
        jk = jackknife(train, inits[0], cfg, jobs=args.jobs, progress=not args.quiet,
                       extra_inits=inits[1:])
        prov["jackknife"] = jk.to_json(res.params)
        vals = jk.rollout_rmse(valid)
        prov["jackknife"]["validation_rollout_rmse_deg"] = {
            v.name: {"rollout_rmse_deg": vals[:, j].tolist(), **percentiles(vals[:, j])}
            for j, v in enumerate(valid)}
    save_params(args.output, res.params, prov)
    print(f"wrote {args.output}: cost {res.cost_init:.4g} -> {res.cost:.4g}, {res.solver} "
          f"({res.status}), {res.fit_time_s:.1f} s")
    for n, v in res.params.values().items():
        print(f"  {n:4s} = {v: .4e}")
    prior = cfg.link1_prior()
    print(f"link-1 length g P2 / P5 = {1e3 * prov['link1_length']['fitted_m']:.2f} mm "
          f"({f'prior {prior}' if prior else 'no prior'})")
    fi = res.fisher
    print(f"normalised Fisher condition number {fi['normalized_condition_number']:.3g}; weakly "
          f"identifiable: {', '.join(fi['weak_parameters']) or 'none'}")
    for name, m in prov.get("validation", {}).items():
        q1, q2 = m["rollout_rmse_deg"]
        print(f"  valid {name}: rollout RMSE q1 {q1:.3f} deg, q2 {q2:.3f} deg")
    if jk is not None:
        rel, se = prov["jackknife"]["relative_se"], prov["jackknife"]["se"]
        print(f"jackknife standard errors ({jk.fit_time_s:.1f} s): " + ", ".join(
            f"{n} {100 * r:.1f} %" if r is not None else f"{n} {se[n]:.1e}" for n, r in rel.items()))
        for name, sp in prov["jackknife"]["validation_rollout_rmse_deg"].items():
            print(f"  valid {name} over the {len(jk.left_out)} refits: rollout RMSE "
                  f"{_percentile_text(sp)}")
    return 0


def _percentile_text(m: dict) -> str:
    """'q1 p10/p50/p90 a/b/c deg, q2 ...' of a ``uncertainty.percentiles`` dict."""
    q1, q2 = ("/".join(f"{m[k][j]:.2f}" for k in ("p10", "p50", "p90")) for j in range(2))
    return f"q1 p10/p50/p90 {q1} deg, q2 {q2} deg"


def _cmd_validate(args: argparse.Namespace) -> int:
    from .validate import plot_validation, pooled_one_step, validate_trajectory

    params = load_params(args.params)
    bags = expand_bags(args.bags)
    trajs = [read_trajectory(b) for b in bags]
    results = [validate_trajectory(t, params) for t in trajs]
    perturbed: list[dict] = [{} for _ in trajs]
    if args.perturb is not None:
        from .uncertainty import percentiles, perturbed_rollout_rmse

        vals = perturbed_rollout_rmse(trajs, params, args.perturb, args.draws, args.seed)
        perturbed = [{"rollout_rmse_perturbed_deg": {"spread": args.perturb, "draws": args.draws,
                                                     "seed": args.seed, **percentiles(vals[:, j])}}
                     for j in range(len(trajs))]
    if args.json:
        for r, extra in zip(results, perturbed, strict=True):
            print(json.dumps({**r.to_json(), **extra}))
    else:
        hz = list(results[0].horizon_angle_p95_deg) if results else []
        print(f"{'bag':34s} {'n':>5s} {'1-step med/p95 deg':>19s} {'dq p95':>7s} "
              + " ".join(f"p95@{h}s" for h in hz) + "   rollout RMSE q1/q2 deg")
        for r in results:
            print(f"{r.name:34s} {r.n_transitions:5d} {r.one_step_angle_median_deg:9.3f}/"
                  f"{r.one_step_angle_p95_deg:<9.3f} {r.one_step_velocity_p95_rad_s:7.3f} "
                  + " ".join(f"{r.horizon_angle_p95_deg[h]:9.2f}" for h in hz)
                  + f"   {r.rollout_rmse_deg[0]:7.3f} / {r.rollout_rmse_deg[1]:7.3f}")
        for r, extra in zip(results, perturbed, strict=True):
            if extra:
                m = extra["rollout_rmse_perturbed_deg"]
                print(f"{r.name:34s} rollout RMSE at parameters x exp(N(0, {args.perturb:g}^2)), "
                      f"{args.draws} draws: {_percentile_text(m)}")
        pooled = pooled_one_step(trajs, params)
        print(f"pooled one-step ({pooled['n_transitions']} transitions): angle median "
              f"{pooled['angle_median_deg']:.3f} deg, p95 {pooled['angle_p95_deg']:.3f} deg, "
              f"velocity p95 {pooled['velocity_p95_rad_s']:.3f} rad/s")
    if args.plot:
        plot_validation(trajs, results, args.plot)
        print(f"wrote {args.plot}", file=sys.stderr)
    return 0


def _cmd_excite(args: argparse.Namespace) -> int:
    from .excite import ExciteConfig, run_excitation

    cfg = ExciteConfig(kind=args.kind, duration_s=args.duration, torque_limit_nm=args.torque_limit,
                       velocity_limit_rad_s=args.velocity_limit, q1_0=args.q1,
                       period_s=args.period, seed=args.seed)
    params = load_params(args.params) if args.params else load_shipped("cell203")
    if Path(args.bag).exists():                   # before a booking, not after it
        raise SysidError(f"{args.bag}: output bag already exists")
    if args.target == "cloudpendulum":
        return _excite_cloudpendulum(args, cfg, params)
    traj = run_excitation(cfg, params)
    write_trajectory(args.bag, traj)
    flag = f" (aborted at {traj.meta['abort_t']:.2f} s)" if traj.aborted else ""
    print(f"wrote {args.bag}: {traj.meta['label']}, {traj.n_samples} samples, peak |dq| "
          f"{abs(traj.dq).max():.1f} rad/s{flag}")
    return 0


FAKE_CLIENT_MODULE = "dp_hardware_bridge.fake_client"


def _excite_cloudpendulum(args: argparse.Namespace, cfg, params: BaseParams) -> int:
    """The excitation through the CloudPendulum bridge loop; bag written whatever the ending."""
    from dp_hardware_bridge.cloudpendulum import (
        CLIENT_MODULE,
        ClientMissingError,
        Secret,
        TokenError,
        import_client_class,
        read_token,
    )

    from .excite import bridge_config_for, run_excitation_bridge

    module = FAKE_CLIENT_MODULE if args.fake_client else CLIENT_MODULE
    try:
        bridge = bridge_config_for(cfg, experiment_type=args.experiment_type, cell_id=args.cell,
                                   preparation_time_s=args.preparation_time, record=args.record,
                                   velocity_abort_rad_s=args.velocity_abort, client_module=module,
                                   token_file=args.token_file or "")
        client = import_client_class(module)()
        try:
            token = read_token(args.token_file or "")
        except TokenError:
            if not args.fake_client:
                raise
            from dp_hardware_bridge.fake_client import VALID_TOKEN

            token = Secret(VALID_TOKEN)
    except ClientMissingError as e:
        raise SysidError(f"{e} For a dry run of `dp-sysid excite` without a cell: --fake-client "
                         "(the bridge loop on the simulated plant) or --target sim.") from None
    except (TokenError, ValueError) as e:
        raise SysidError(str(e)) from None

    def log(level: str, text: str) -> None:   # text is masked by the session
        print(f"[{level}] {text}", file=sys.stderr, flush=True)

    where = "fake client" if args.fake_client else f"CloudPendulum cell {bridge.cell_id}"
    print(f"excite {cfg.kind} via {where} ({bridge.experiment_type}, {cfg.duration():g} s, "
          f"booking {bridge.experiment_time_s:g} s)", file=sys.stderr)
    res = run_excitation_bridge(cfg, params, bridge, client, token, log=log)
    traj = res.traj
    write_trajectory(args.bag, traj, t0_ns=traj.meta["t0_ns"], effort=res.effort)
    b = traj.meta["bridge"]
    if cfg.kind == "free-swing" and b["initial_state_requested"]:
        dq1 = abs(b["initial_state_measured"][0] - b["initial_state_requested"][0])
        if dq1 > 0.1:
            print(f"warning: the free swing started at q1 = {b['initial_state_measured'][0]:.2f} rad, "
                  f"not the requested {b['initial_state_requested'][0]:.2f} rad (the cell's "
                  "preparation did not reach initial_state): the bag holds the swing from the "
                  "state the cell was in", file=sys.stderr)
    flag = (f" (aborted at {traj.meta['abort_t']:.2f} s: {traj.meta['abort_reason']})"
            if traj.aborted else "")
    print(f"wrote {args.bag}: {traj.meta['label']}, {traj.n_samples} samples, peak |dq| "
          f"{abs(traj.dq).max():.1f} rad/s, video {b['video_url'] or '-'}{flag}")
    if b["reason"] == "shutdown":
        return 130
    return 1 if traj.aborted else 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="dp-sysid", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)

    p = sub.add_parser("import-npz", help="CloudPendulum .npz archive(s) -> one bag per trajectory "
                       "(a closed-loop ctrlrun_*.npz -> one bag)")
    p.add_argument("files", nargs="+")
    p.add_argument("-o", "--output", required=True, help="folder for the bags")
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    p.set_defaults(func=_cmd_import)

    p = sub.add_parser("fit", help="fit the 12 base parameters to bags")
    p.add_argument("bags", nargs="+", help="training bags (or folders of bags)")
    p.add_argument("--valid", nargs="+", help="validation bags, reported in the provenance")
    p.add_argument("--params-init", nargs="+", metavar="FILE",
                   help="initial parameters (YAML, or JSON with the 12 values): the first sets the "
                        "bounds and scales, each is a start (default: shipped cell203)")
    p.add_argument("--config", help="fit config YAML (default: dp_sysid/config/fit.yaml)")
    p.add_argument("--window-steps", type=int)
    p.add_argument("--solver", choices=("ipopt", "trf"))
    p.add_argument("--starts", type=int)
    p.add_argument("--max-iter", type=int)
    p.add_argument("--link1-length", type=float, metavar="M",
                   help="prior on the link-1 length g P2 / P5, m (default: the config's, 0.05 for "
                        "CloudPendulum; 0: no prior)")
    p.add_argument("--cell", type=int, help="cell number for the provenance")
    p.add_argument("-q", "--quiet", action="store_true", help="no solver log")
    p.add_argument("--jackknife", action="store_true",
                   help="also refit once per training bag without it: each parameter's jackknife "
                        "standard error and the spread of the validation RMSE, in the provenance")
    p.add_argument("--jobs", type=int, default=1, help="--jackknife: refits in parallel processes")
    p.add_argument("-o", "--output", required=True, help="output parameter YAML")
    p.set_defaults(func=_cmd_fit)

    p = sub.add_parser("validate", help="prediction and rollout errors of parameters on bags")
    p.add_argument("params")
    p.add_argument("bags", nargs="+")
    p.add_argument("--json", action="store_true", help="one JSON object per bag")
    p.add_argument("--plot", help="figure of measured vs simulated angles (PNG)")
    p.add_argument("--perturb", type=float, metavar="SPREAD",
                   help="also the rollout RMSE at the parameters x exp(N(0, SPREAD^2)) (e.g. 0.01: "
                        "1 %% log-normal): p10/p50/p90 over --draws draws")
    p.add_argument("--draws", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_cmd_validate)

    p = sub.add_parser("excite", help="run an excitation on the simulated plant or a CloudPendulum "
                                      "cell into a bag")
    p.add_argument("--kind", choices=("free-swing", "multisine", "chirp"), required=True)
    p.add_argument("--duration", type=float, default=None, help="s (default per kind)")
    p.add_argument("--q1", type=float, default=1.0, help="free swing: release angle q1(0), rad")
    p.add_argument("--torque-limit", type=float, default=0.06, help="N m")
    p.add_argument("--velocity-limit", type=float, default=20.0, help="rad/s guard / bound")
    p.add_argument("--period", type=float, default=0.005, help="control period, s")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--params", help="design model (multisine) and, for --target sim, the plant "
                                    "(default: shipped cell203)")
    p.add_argument("--target", choices=("sim", "cloudpendulum"), default="sim",
                   help="sim: the simulated plant; cloudpendulum: a real cell through the bridge's "
                        "session loop (organisers' client, token from $CLOUDPENDULUM_TOKEN or --token-file)")
    p.add_argument("--cell", type=int, default=203, help="cloudpendulum: cell id")
    p.add_argument("--experiment-type", choices=("Acrobot", "DoublePendulum", "Pendubot"), default="Acrobot",
                   help="cloudpendulum: experiment type (the excitation drives the elbow)")
    p.add_argument("--token-file", help="cloudpendulum: file holding the user token (chmod 600); "
                                        "default $CLOUDPENDULUM_TOKEN. Never give the token itself")
    p.add_argument("--preparation-time", type=float, default=0.0,
                   help="cloudpendulum: organisers' preparation time, s (free swing: moves to q1(0))")
    p.add_argument("--no-record", dest="record", action="store_false",
                   help="cloudpendulum: no video recording")
    p.add_argument("--velocity-abort", type=float, default=40.0,
                   help="cloudpendulum: bridge's local abort, rad/s")
    p.add_argument("--fake-client", action="store_true",
                   help="cloudpendulum: the test double on the simulated plant (dry run, "
                        "options in $DP_FAKE_CLIENT)")
    p.add_argument("--bag", required=True, help="output bag folder")
    p.set_defaults(func=_cmd_excite)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (SysidError, ParamsError) as e:
        print(f"dp-sysid: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


__all__ = ["main", "build_parser", "expand_bags", "load_init"]


if __name__ == "__main__":
    sys.exit(main())
