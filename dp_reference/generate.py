"""Turn an OCP solution into a ``Reference`` (hold appended, provenance, metrics); no ROS."""

from __future__ import annotations

import platform
from dataclasses import replace
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from dp_model import ROBOTS, BaseParams, load_params, rollout, shipped_params_path

from .ocp import X_STAR, OcpConfig, OcpSolution, SwingUpResult, load_ocp_config, solve_swing_up
from .reference_file import Reference, shipped_reference_path

ROBOT_NAMES = ("acrobot", "pendubot")
MODE_NAMES = ("compliant", "assisted")


class GenerationError(RuntimeError):
    """No warm start converged at any duration tried."""


def append_hold(X: np.ndarray, U: np.ndarray, hold_s: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Append ``hold_s`` of X = x*, U = 0 (upright is an equilibrium at zero torque and velocity)."""
    m = int(round(hold_s / dt))
    if m <= 0:
        return X, U
    Xh = np.hstack([X, np.repeat(X_STAR.reshape(-1, 1), m, axis=1)])
    Uh = np.hstack([U, np.zeros((U.shape[0], m))])
    return Xh, Uh


def metrics(X: np.ndarray, U: np.ndarray, dt: float, params: BaseParams, substeps: int = 1
            ) -> dict[str, Any]:
    """Swing-up figures: integral tau^2 dt (N^2 m^2 s), peak |dq| (rad/s), open-loop drift (rad)."""
    tau2 = (U**2).sum(axis=1) * dt
    Xr = rollout(X[:, 0], U.T, dt, params, substeps=substeps).T
    return {
        "tau2_integral": float(tau2.sum()),
        "tau2_integral_per_joint": tau2.tolist(),
        "peak_abs_dq_rad_s": float(np.abs(X[2:]).max()),
        "peak_abs_tau_nm": np.abs(U).max(axis=1).tolist(),
        # Re-simulating U open loop from X0 drifts from X: RK4 at 20 ms is unstable where the
        # smoothed Coulomb term is stiff (|dq| < ~0.1 rad/s), so this is a diagnostic only.
        "open_loop_drift_max": float(np.abs(Xr - X).max()),
    }


def reference_from_result(result: SwingUpResult, params: BaseParams, config: OcpConfig,
                          params_file: str | Path | None = None) -> Reference:
    """Build the ``Reference`` (swing-up + hold) with full provenance from a converged result."""
    sol = result.solution
    if sol is None:
        raise GenerationError(f"{result.robot}/{result.mode}: no converged solution")
    dt = config.dt_s
    U = sol.U.copy()
    if result.mode == "compliant":
        U[ROBOTS[result.robot].passive] = 0.0          # already exactly 0: not a variable
    X, Uh = append_hold(sol.X, U, config.hold_s, dt)
    final = [a for a in result.attempts if a["T"] == result.duration_s][-1]
    meta: dict[str, Any] = {
        "robot": result.robot, "mode": result.mode, "T": result.duration_s, "hold_s": config.hold_s,
        "swing_up_nodes": sol.U.shape[1], "dt": dt,
        "torque_bounds_nm": config.torque_bounds(result.robot, result.mode).tolist(),
        "dq_max_rad_s": config.dq_max_rad_s, "R_ref": config.r_ref(result.robot).tolist(),
        "terminal_weight": config.terminal_weight, "rk4_substeps": config.rk4_substeps,
        "x_star": X_STAR.tolist(),
        "params_sha256": params.sha256(), "params_file": Path(params_file).name if params_file else None,
        "params_provenance": params.provenance,
        "ipopt_status": sol.status, "ipopt_success": sol.converged, "ipopt_iterations": sol.iterations,
        "ipopt_time_s": round(sol.solve_time_s, 3),
        "ipopt_total_iterations": result.total_iterations,
        "ipopt_total_time_s": round(result.total_time_s, 3),
        "cost": sol.cost, "max_defect": sol.max_defect, "terminal_error": sol.terminal_error,
        "warm_start": result.strategy, "warm_start_final_stage": final["stage"],
        "attempts": result.attempts, "t_search": result.t_search,
        "t_choice": ("given (--duration)" if result.duration_forced
                     else f"shortest converging T on the grid {list(config.duration_grid_s)} s"),
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(config).items()},
        "software": {"casadi": ca.__version__, "numpy": np.__version__, "python": platform.python_version()},
    }
    meta.update(metrics(sol.X, U, dt, params, config.rk4_substeps))
    return Reference(X=X, U=Uh, dt=dt, robot=result.robot, mode=result.mode,
                     params_sha256=params.sha256(), meta=meta)


def generate(robot: str, mode: str, params_file: str | Path | None = None,
             duration_s: float | None = None, config: OcpConfig | None = None,
             out: str | Path | None = None, print_level: int | None = None, log=print,
             seed: OcpSolution | None = None) -> Reference:
    """Solve, build and (if ``out``) save one reference. Raises ``GenerationError`` if nothing converges."""
    params_file = Path(params_file) if params_file is not None else shipped_params_path()
    params = load_params(params_file)
    config = config or load_ocp_config()
    result = solve_swing_up(params, robot, mode, config, duration_s, log=log, print_level=print_level,
                            seed=seed)
    if not result.converged:
        raise GenerationError(f"{robot}/{mode}: no warm start converged for T in "
                              f"{[t['T'] for t in result.t_search]} s")
    ref = reference_from_result(result, params, config, params_file)
    if out is not None:
        ref.save(out)
    return ref


def generate_defaults(params_file: str | Path | None = None, out_dir: str | Path | None = None,
                      config: OcpConfig | None = None, print_level: int | None = None, log=print
                      ) -> list[Reference]:
    """Regenerate the four shipped references ``{robot}_{mode}_cell203.npz`` (T searched).

    Compliant first; its swing-up seeds the assisted OCP (a feasible point of it).
    """
    refs = []
    for robot in ROBOT_NAMES:
        seed = None
        for mode in MODE_NAMES:
            path = shipped_reference_path(robot, mode)
            if out_dir is not None:
                path = Path(out_dir) / path.name
            cfg = config or load_ocp_config()
            if seed is None and 0 < cfg.seed_substeps < cfg.rk4_substeps:
                # The cheap coarse-step OCP converges from the cold-start chain; its solution
                # seeds the fine one (it reaches lower-cost optima than a cold fine solve).
                coarse = replace(cfg, rk4_substeps=cfg.seed_substeps)
                log(f"[dp-reference] {robot}/{mode}: seeding with {cfg.seed_substeps} RK4 substep(s)")
                cref = generate(robot, mode, params_file, None, coarse, None, print_level, log)
                n = cref.swing_up_nodes
                seed = OcpSolution(cref.X[:, :n + 1], cref.U[:, :n], "", True, 0, 0.0, 0.0, 0.0, 0.0)
            ref = generate(robot, mode, params_file, None, cfg, path, print_level, log, seed)
            N = ref.swing_up_nodes
            seed = OcpSolution(ref.X[:, :N + 1], ref.U[:, :N], "", True, 0, 0.0, 0.0, 0.0, 0.0)
            refs.append(ref)
    return refs


def summary_lines(ref: Reference) -> list[str]:
    """Human-readable summary of a reference (used by ``dp-reference show``)."""
    m = ref.meta
    lines = [
        f"file            {ref.path}",
        f"robot / mode    {ref.robot} / {ref.mode}",
        f"nodes, dt       {ref.nodes} nodes, dt = {ref.dt:g} s (swing-up T = {m.get('T')} s, "
        f"hold {m.get('hold_s')} s)",
        f"params          {m.get('params_file')} sha256 {ref.params_sha256}",
        f"bounds          |tau| <= {m.get('torque_bounds_nm')} N m, |dq| <= {m.get('dq_max_rad_s')} rad/s",
        f"weights         R_ref = diag{tuple(m.get('R_ref', []))}, terminal {m.get('terminal_weight')}, "
        f"rk4 substeps {m.get('rk4_substeps')}",
        f"IPOPT           {m.get('ipopt_status')} (success {m.get('ipopt_success')}), "
        f"{m.get('ipopt_iterations')} it, {m.get('ipopt_time_s')} s; all attempts "
        f"{m.get('ipopt_total_iterations')} it, {m.get('ipopt_total_time_s')} s",
        f"warm start      {m.get('warm_start')} ({m.get('warm_start_final_stage')})",
        f"int tau^2 dt    {m.get('tau2_integral', float('nan')):.6g} N^2 m^2 s "
        f"(per joint {np.round(m.get('tau2_integral_per_joint', []), 8).tolist()})",
        f"peak |dq|       {m.get('peak_abs_dq_rad_s', float('nan')):.4f} rad/s",
        f"peak |tau|      {np.round(m.get('peak_abs_tau_nm', []), 6).tolist()} N m",
        f"defect, x_N err {m.get('max_defect', float('nan')):.2e}, "
        f"{m.get('terminal_error', float('nan')):.2e}",
        "T search        " + ", ".join(f"{t['T']:g} s: {'ok' if t['converged'] else 'failed'}"
                                       f" ({t['iterations']} it, {t['time_s']} s)"
                                       for t in m.get("t_search", [])),
    ]
    return lines
