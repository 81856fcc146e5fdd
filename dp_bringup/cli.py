"""``dp-bringup``: start the whole simulated graph (in place of a launch file) and report runs.

``dp-bringup sim --robot {acrobot,pendubot} [--mode compliant|assisted] [--duration S]
[--params FILE] [--plant-params FILE] [--reference FILE] [--disturbance jump@5 ...]
[--lockstep | --realtime [--realtime-priority N]] [--rate HZ] [--processes | --in-process]
[--run-dir DIR] [--bag DIR]
[--no-report] [--no-plot] [--domain-id N] [--seed N]``

Writes ``runs/<time>_<robot>_<mode>/`` (or ``--run-dir``): ``bag/`` (rosbag2, mcap),
``params.yaml`` (every node's parameters), ``report.txt``, ``report.json``, ``figure.png``,
``logs/`` (``--processes``), and prints where they are. Defaults: compliant, lock-step,
in-process, 400 Hz, duration = reference length + 1 s. Exit code 0 for a completed run
(even one that did not swing up: read the report), 1 for an abort, crash or interruption.

``dp-bringup report BAG [--json] [--plot FIG.png] [--params FILE]``: Table IV/V of a bag.
``dp-bringup benchmark --robot R --cells 201,... --trials N --duration S [--protocol P] [--jobs N]
[--seed S] -o DIR``: organizer-style disturbance benchmark, see ``dp_bringup.benchmark``.
``dp-bringup robustness --robot R [--quick] [--monte-carlo N] [--jobs N | --scheduler ADDR] [-o DIR]``:
RealAIGym-style robustness grid, see ``dp_bringup.robustness``.
``dp-bringup robustness-diff --before RUN... --after RUN...``: the same trials before and after a
change, gained and lost trial by trial, with a sign test, see ``dp_bringup.robustness_diff``.
Disturbance presets: see ``dp_bringup.graph``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from dp_hardware_bridge.disturbances import shorthand_forms
from dp_hardware_bridge.fake_client import CALL_TIME_SETS

from .graph import SimOptions, default_domain_id, node_specs, params_yaml

#: ``dp-bringup hardware`` default: the composed answer path (docs/decisions/0021-composed-answer-path.md).
HARDWARE_COMPOSED = True


def _output_args(p: argparse.ArgumentParser) -> None:
    """Run folder, bag, report and DDS domain: the same for ``sim`` and ``hardware``."""
    p.add_argument("--run-dir", default="", help="output folder (default runs/<time>_<robot>_<mode>)")
    p.add_argument("--bag", default="", help="bag directory (default <run-dir>/bag)")
    p.add_argument("--no-record", dest="record", action="store_false", help="no bag (and no report)")
    p.add_argument("--report", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--plot", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: unique)")
    p.add_argument("--recovery", action=argparse.BooleanOptionalAction, default=True,
                   help="NMPC recovery: brake and swing up again when the upright is lost")
    p.add_argument("--adapt", action=argparse.BooleanOptionalAction, default=False,
                   help="with recovery: identify the plant online after a lost swing-up and "
                        "re-plan the reference for it (dp_nmpc/adaptive.py)")
    p.add_argument("--startup", action=argparse.BooleanOptionalAction, default=True,
                   help="with recovery: excite and identify the cell before the first swing-up as "
                        "the robot file's startup: section says (dp_nmpc/startup.py)")


def _sim_parser(sub) -> None:
    p = sub.add_parser("sim", help="simulated plant + estimator + reference + NMPC + supervisor")
    p.add_argument("--robot", choices=("acrobot", "pendubot"), required=True)
    p.add_argument("--mode", choices=("compliant", "assisted"), default="compliant")
    p.add_argument("--duration", type=float, default=0.0, help="simulated s (0: reference + 1 s)")
    p.add_argument("--params", default="", help="controller model YAML (default: shipped cell203)")
    p.add_argument("--plant-params", default="", help="plant model YAML (default: the controller's)")
    p.add_argument("--reference", default="", help="reference .npz (default: shipped for robot/mode)")
    p.add_argument("--disturbance", action="append", default=[],
                   help=f"{', '.join(shorthand_forms())}, or a JSON object (repeatable)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--lockstep", dest="lockstep", action="store_true", default=True)
    g.add_argument("--realtime", dest="lockstep", action="store_false")
    g2 = p.add_mutually_exclusive_group()
    g2.add_argument("--in-process", dest="in_process", action="store_true", default=True)
    g2.add_argument("--processes", dest="in_process", action="store_false")
    p.add_argument("--rate", type=float, default=SimOptions.rate_hz, help="control rate, Hz (plant period)")
    p.add_argument("--realtime-priority", type=int, default=50, metavar="N",
                   help="--realtime: SCHED_FIFO priority 1..99 of the plant loop and of every "
                        "control-path executor (the recorder N-10); falls back to nice -10, then "
                        "normal, and says so; 0 = normal priority (default 50)")
    _output_args(p)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--timeout", type=float, default=0.0, help="wall-clock limit, s (0: none)")


def _hardware_parser(sub) -> None:
    p = sub.add_parser("hardware", help="the same control path on a real CloudPendulum cell (bridge "
                                        "in place of the sim plant; real time; composed by default)")
    p.add_argument("--robot", choices=("acrobot", "pendubot"), required=True)
    p.add_argument("--mode", choices=("compliant", "assisted"), default="compliant")
    p.add_argument("--cell", type=int, default=203, help="CloudPendulum cell id")
    p.add_argument("--duration", type=float, default=0.0,
                   help="booking length, s (0: reference + 1 s; development bookings <= 60 s)")
    p.add_argument("--params", default="", help="controller model YAML (default: shipped cell203)")
    p.add_argument("--reference", default="", help="reference .npz (default: shipped for robot/mode)")
    p.add_argument("--rate", type=float, default=SimOptions.rate_hz, help="control rate, Hz")
    p.add_argument("--token-file", default="", help="file holding the user token "
                                                    "(default: $CLOUDPENDULUM_TOKEN)")
    p.add_argument("--fake-client", action="store_true",
                   help="dry run against dp_hardware_bridge.fake_client (SimPlant, wall clock; "
                        "no token needed)")
    p.add_argument("--fake-call-times", choices=("instant", *CALL_TIME_SETS), default="instant",
                   help="--fake-client: answer at once (default), or replay the request durations "
                        "measured on the real platform (cell202: its latency and stalls)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--composed", dest="composed", action="store_true", default=HARDWARE_COMPOSED,
                   help="one process: the bridge's loop thread estimates, controls and supervises "
                        "each sample itself, topics published off that path"
                        + (" (default)" if HARDWARE_COMPOSED else ""))
    g.add_argument("--separate-processes", dest="composed", action="store_false",
                   help="one process per node (bridge, estimator, reference server, NMPC, supervisor)"
                        + ("" if HARDWARE_COMPOSED else " (default)"))
    p.add_argument("--realtime-priority", type=int, default=50, metavar="N",
                   help="SCHED_FIFO priority 1..99 of every control-path process (bridge, "
                        "estimator, reference server, NMPC, supervisor; the recorder N-10); falls "
                        "back to nice -10, then normal, and says so; 0 = normal (default 50)")
    _output_args(p)
    p.add_argument("--timeout", type=float, default=0.0, help="wall-clock limit, s (0: none)")
    p.set_defaults(plant_params="", disturbance=[], lockstep=False, in_process=False, seed=0)


def options_from_args(a: argparse.Namespace) -> tuple[SimOptions, Path]:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    tag = "_".join([a.robot, a.mode] + (["dist"] if a.disturbance else []))
    run_dir = Path(a.run_dir) if a.run_dir else Path("runs") / f"{stamp}_{tag}"
    if run_dir.exists() and any(run_dir.iterdir()):
        raise SystemExit(f"dp-bringup: {run_dir} exists and is not empty")
    bag = Path(a.bag) if a.bag else run_dir / "bag"
    opts = SimOptions(robot=a.robot, mode=a.mode, duration_s=a.duration, params_file=a.params,
                      plant_params_file=a.plant_params, reference_file=a.reference,
                      disturbances=list(a.disturbance), lockstep=a.lockstep, rate_hz=a.rate,
                      in_process=a.in_process, bag_dir=bag if a.record else None, record=a.record,
                      domain_id=a.domain_id if a.domain_id is not None else default_domain_id(),
                      seed=a.seed, recovery=a.recovery, adapt=a.adapt, startup=a.startup,
                      realtime_priority=a.realtime_priority)
    if getattr(a, "cmd", "") == "hardware":
        opts.hardware = True
        opts.cell_id = a.cell
        if a.token_file:
            opts.bridge_overrides["token_file"] = a.token_file
        opts.composed = bool(a.composed)
        if a.fake_client:
            opts.bridge_overrides["client_module"] = "dp_hardware_bridge.fake_client"
            if a.fake_call_times != "instant":
                raw = json.loads(os.environ.get("DP_FAKE_CLIENT", "{}") or "{}")
                opts.extra_env["DP_FAKE_CLIENT"] = json.dumps({**raw, "call_times": a.fake_call_times})
        elif a.fake_call_times != "instant":
            raise SystemExit("dp-bringup hardware: --fake-call-times needs --fake-client")
    return opts, run_dir


def run_sim(opts: SimOptions, run_dir: Path, report: bool = True, plot: bool = True,
            wall_timeout_s: float = 0.0, quiet: bool = False, on_started=None) -> dict[str, Any]:
    """Run one simulation (the API behind ``dp-bringup sim``); returns paths and the result."""
    from tqdm import tqdm

    run_dir.mkdir(parents=True, exist_ok=True)
    specs = node_specs(opts)
    (run_dir / "params.yaml").write_text(params_yaml(specs))
    meta = opts.summary()
    duration = meta["duration_s"]
    bar = tqdm(total=round(duration, 2), unit="sim s", desc=f"{opts.robot} {opts.mode}",
               disable=quiet or None, bar_format="{l_bar}{bar}| {n:.2f}/{total:.2f} sim s [{elapsed}]")

    def progress(t: float) -> None:
        bar.n = round(min(t, duration), 2)
        bar.refresh()

    try:
        if opts.in_process:
            from .inprocess import run_in_process

            result = run_in_process(opts, specs, meta, progress, wall_timeout_s)
        else:
            from .processes import run_processes

            result = run_processes(opts, specs, run_dir, meta, progress, wall_timeout_s, on_started)
        progress(result.sim_time_s)
    finally:
        bar.close()
    out: dict[str, Any] = {"run_dir": run_dir, "result": result, "bag": result.bag_dir}
    if result.bag_dir is not None and report:
        from .provenance import provenance
        from .report import write_report_files

        # Every node's parameters (params.yaml) are the run's configuration.
        out.update(write_report_files(result.bag_dir, run_dir, plot=plot,
                                      params_file=opts.params_file or None,
                                      provenance=provenance(params_yaml(specs), opts.seed)))
    return out


def _report_main(a: argparse.Namespace) -> int:
    from .bagdata import BagError, read_run
    from .report import compute_report, format_report

    try:
        run = read_run(a.bag, progress=True)
    except BagError as e:
        print(f"dp-bringup report: {e}", file=sys.stderr)
        return 1
    import dp_model

    rep = compute_report(run, dp_model.load_params(a.params) if a.params else None)
    print(json.dumps(rep, indent=2, sort_keys=True, default=str) if a.json else format_report(rep))
    if a.plot:
        from .figure import plot_run

        print(f"figure: {plot_run(run, a.plot, rep)}", file=sys.stderr)
    return 0


def _layout(opts: SimOptions) -> str:
    if opts.hardware and opts.composed:
        return "composed (one process answers each sample)"
    return "in-process" if opts.in_process else "one process per node"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dp-bringup", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    _sim_parser(sub)
    _hardware_parser(sub)
    r = sub.add_parser("report", help="Table IV/V and Fig. 2 of a recorded run")
    r.add_argument("bag")
    r.add_argument("--json", action="store_true")
    r.add_argument("--plot", default="", metavar="FIG.png")
    r.add_argument("--params", default="", help="controller model YAML (default: the run's)")
    from .benchmark import add_parser as _add_benchmark_parser

    _add_benchmark_parser(sub)
    from .robustness import add_parser as _add_robustness_parser

    _add_robustness_parser(sub)
    from .robustness_diff import add_parser as _add_diff_parser

    _add_diff_parser(sub)

    from .replay import add_parser as _add_replay_parser

    _add_replay_parser(sub)
    a = p.parse_args(argv)
    if a.cmd == "replay":
        from .replay import replay_main

        return replay_main(a)
    if a.cmd == "report":
        return _report_main(a)
    if a.cmd == "benchmark":
        from .benchmark import benchmark_main

        return benchmark_main(a)
    if a.cmd == "robustness":
        from .robustness import robustness_main

        return robustness_main(a, argv)
    if a.cmd == "robustness-diff":
        from .robustness_diff import diff_main

        return diff_main(a)
    opts, run_dir = options_from_args(a)
    print(f"[dp-bringup] {opts.robot} {opts.mode}, {'lock-step' if opts.lockstep else 'real-time'} "
          f"{opts.rate_hz:g} Hz, {_layout(opts)}, "
          f"ROS_DOMAIN_ID={opts.domain_id}, {opts.resolved_duration_s():.2f} s -> {run_dir}", flush=True)
    out = run_sim(opts, run_dir, report=a.report and a.record, plot=a.plot,
                  wall_timeout_s=a.timeout)
    res = out["result"]
    print(f"[dp-bringup] run ended ({res.reason}) after {res.sim_time_s:.2f} sim s in "
          f"{res.wall_time_s:.1f} s wall" + (f": {res.error}" if res.error else ""))
    if "report_txt" in out:
        print(Path(out["report_txt"]).read_text())
    print(f"[dp-bringup] run folder: {run_dir}")
    for k in ("bag", "report_txt", "report_json", "figure"):
        if out.get(k) is not None:
            print(f"  {k:<12} {out[k]}")
    if not opts.in_process:
        print(f"  {'logs':<12} {run_dir / 'logs'}")
    aborted = False
    if "report_json" in out:
        aborted = json.loads(Path(out["report_json"]).read_text()).get("aborted", False)
    return 0 if res.reason == "duration" and not aborted else 1


if __name__ == "__main__":
    raise SystemExit(main())
