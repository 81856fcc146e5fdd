"""``dp-reference``: generate, inspect and plot swing-up references (no ROS).

    dp-reference generate --robot acrobot --mode compliant --params dp_model/params/cell203.yaml \\
        [--duration 3.0] -o acrobot.npz
    dp-reference generate-defaults        # regenerates dp_reference/references/*_cell203.npz
    dp-reference show FILE.npz
    dp-reference plot FILE.npz -o FIG.png
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dp_model import load_params

from .generate import MODE_NAMES, ROBOT_NAMES, GenerationError, generate, generate_defaults, summary_lines
from .ocp import load_ocp_config
from .reference_file import ReferenceFileError, load_reference


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="dp-reference", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)

    def ocp_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--params", type=Path, default=None,
                       help="parameter YAML (default: the shipped cell-203 file)")
        p.add_argument("--config", type=Path, default=None,
                       help="OCP settings YAML (default: dp_reference/config/ocp.yaml)")
        p.add_argument("--print-level", type=int, default=None, help="IPOPT print level (0 = silent)")

    g = sub.add_parser("generate", help="solve the swing-up OCP and write a reference .npz")
    g.add_argument("--robot", choices=ROBOT_NAMES, required=True)
    g.add_argument("--mode", choices=MODE_NAMES, required=True)
    ocp_args(g)
    g.add_argument("--duration", type=float, default=None,
                   help="swing-up duration T, s (default: shortest converging T of the grid)")
    g.add_argument("-o", "--output", type=Path, required=True)

    d = sub.add_parser("generate-defaults", help="regenerate the four shipped cell-203 references")
    ocp_args(d)
    d.add_argument("--out-dir", type=Path, default=None, help="default: the package's references/")

    s = sub.add_parser("show", help="print a reference's summary and provenance")
    s.add_argument("file", type=Path)
    s.add_argument("--params", type=Path, default=None, help="also check the sha256 against this file")

    p = sub.add_parser("plot", help="plot angles, velocities and torques vs time")
    p.add_argument("file", type=Path)
    p.add_argument("-o", "--output", type=Path, required=True)
    return ap


def plot_reference(ref, out: Path) -> Path:
    """Three panels (angles rad, velocities rad/s, torques N m) vs time s, written to ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = ref.times
    fig, ax = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for i, name in enumerate(("q1 shoulder", "q2 elbow")):
        ax[0].plot(t, ref.X[i], label=name)
        ax[1].plot(t, ref.X[2 + i], label=f"d{name}")
        ax[2].step(t[:-1], ref.U[i], where="post", label=f"tau{i + 1}")
    vmax = ref.meta.get("dq_max_rad_s")
    if vmax:
        for s in (-1, 1):
            ax[1].axhline(s * vmax, color="k", lw=0.5, ls="--")
    for b, c in zip(ref.meta.get("torque_bounds_nm", []), ("C0", "C1"), strict=False):
        if b > 0:
            for s in (-1, 1):
                ax[2].axhline(s * b, color=c, lw=0.5, ls="--")
    T = ref.meta.get("T")
    for a in ax:
        if T is not None:
            a.axvline(T, color="gray", lw=0.8, ls=":")
        a.legend(loc="upper right", fontsize=8)
        a.grid(alpha=0.3)
    ax[0].set_ylabel("angle [rad]")
    ax[1].set_ylabel("velocity [rad/s]")
    ax[2].set_ylabel("torque [N m]")
    ax[2].set_xlabel("time [s]")
    ax[0].set_title(f"{ref.robot} / {ref.mode}: T = {T} s, int tau^2 dt = "
                    f"{ref.meta.get('tau2_integral', float('nan')):.3g}")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.cmd in ("generate", "generate-defaults"):
            config = load_ocp_config(args.config)

            def log(msg: str) -> None:
                print(msg, flush=True)

            if args.cmd == "generate":
                refs = [generate(args.robot, args.mode, args.params, args.duration, config, args.output,
                                 args.print_level, log)]
            else:
                refs = generate_defaults(args.params, args.out_dir, config, args.print_level, log)
            for ref in refs:
                print("\n".join(summary_lines(ref)), flush=True)
            return 0
        params = load_params(args.params) if getattr(args, "params", None) else None
        ref = load_reference(args.file, params=params)
        if args.cmd == "show":
            print("\n".join(summary_lines(ref)))
        else:
            print(plot_reference(ref, args.output))
        return 0
    except (ReferenceFileError, GenerationError, ValueError) as e:
        print(f"dp-reference: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
