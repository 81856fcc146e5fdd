"""A run figure like the spec's Fig. 2: continuous angles, filtered velocity, NMPC vs sent
commands, shoulder phase portrait (matplotlib Agg, no display needed)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from .bagdata import RunData


def plot_run(run: RunData, path: str | Path, rep: dict[str, Any] | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    st, nc, cmd = run.state, run.nmpc_command, run.command
    t0 = float(rep["nmpc_start_s"]) if rep and rep.get("nmpc_start_s") is not None else (
        float(st.t[0]) if len(st) else 0.0)
    fig, ax = plt.subplots(2, 2, figsize=(12, 7.5))
    (a_q, a_dq), (a_u, a_ph) = ax
    colors = ("tab:blue", "tab:orange")
    ref = run.reference
    for j, name in enumerate(("shoulder q1", "elbow q2")):
        if len(st):
            a_q.plot(st.t - t0, st.position[:, j], color=colors[j], lw=1.0, label=name)
            a_dq.plot(st.t - t0, st.velocity[:, j], color=colors[j], lw=0.8, label=f"d{name.split()[1]}")
        if ref is not None:
            a_q.plot(ref["t"], ref["X"][j], color=colors[j], lw=0.8, ls="--", alpha=0.7)
    a_q.axhline(math.pi, color="k", lw=0.5, ls=":")
    if len(st):
        a_q.set_xlim(right=float(st.t[-1] - t0))
    a_q.set(ylabel="angle (rad, continuous)", title="Continuous angles (dashed: reference)")
    a_dq.set(ylabel="velocity (rad/s)", title="Filtered velocity (/state)")
    robot = (rep or {}).get("robot", "pendubot")
    act = 0 if robot == "pendubot" else 1
    if len(nc):
        a_u.plot(nc.t - t0, nc.effort[:, act] * 1e3, color="tab:gray", lw=1.2, label="NMPC (/nmpc/command)")
    if len(cmd):
        a_u.plot(cmd.t - t0, cmd.effort[:, act] * 1e3, color="tab:red", lw=0.7, label="sent (/command)")
        a_u.plot(cmd.t - t0, cmd.effort[:, 1 - act] * 1e3, color="tab:green", lw=0.7,
                 label="sent, passive joint")
    a_u.set(xlabel="time since NMPC start (s)", ylabel="torque (mN m)",
            title=f"Commands, {('shoulder', 'elbow')[act]} driven")
    if len(st):
        a_ph.plot(st.position[:, 0], st.velocity[:, 0], color="tab:blue", lw=0.6)
        a_ph.plot(st.position[-1, 0], st.velocity[-1, 0], "o", color="tab:red", ms=4)
    a_ph.axvline(math.pi, color="k", lw=0.5, ls=":")
    a_ph.set(xlabel="q1 (rad)", ylabel="dq1 (rad/s)", title="Shoulder phase portrait")
    for a in (a_q, a_dq, a_u):
        for d in (rep or {}).get("disturbances", []):
            a.axvline(d["t_s"] - t0, color="tab:purple", lw=0.8, ls="--")
        a.grid(alpha=0.3)
        a.legend(loc="best", fontsize=8)
    a_q.set_xlabel("time since NMPC start (s)")
    a_dq.set_xlabel("time since NMPC start (s)")
    a_ph.grid(alpha=0.3)
    if rep:
        fig.suptitle(f"{rep['robot']} {rep.get('mode')}: final |q1-pi| = "
                     f"{rep.get('final_abs_q1_minus_pi_rad', float('nan')):.4f} rad, peak |dq| = "
                     f"{rep.get('peak_abs_dq_filtered_rad_s', float('nan')):.1f} rad/s, failed solves "
                     f"{rep['failed_solves']}/{rep['loop_steps']}", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


__all__ = ["plot_run", "np"]
