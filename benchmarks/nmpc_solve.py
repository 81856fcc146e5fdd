"""NMPC speed in closed loop against SimPlant (no ROS), and the IPOPT baseline.

For each robot (compliant, shipped cell-203 reference, default plant realism):
  - SQP-RTI: per-update total (feedback + preparation) and feedback-phase time, measured
    around ``step()`` / ``feedback()``: mean, SD, p50, p99, max; failed solves; final error.
  - Baseline: the same OCP (same model, weights, bounds, soft velocity slacks, horizon) solved
    to convergence by CasADi ``nlpsol`` IPOPT, warm-started, at a subsample of the same
    closed-loop states; the ratio of mean times.

    .venv/bin/python benchmarks/nmpc_solve.py [--robots pendubot acrobot] [--baseline-every 40]
        [--nmpc '{"horizon": 36}']

The Python garbage collector is frozen and disabled during the timed loop (as the NMPC node
does): collections are 7-10 ms pauses unrelated to the solver.
"""

from __future__ import annotations

import argparse
import gc
import json
import time

import casadi as ca
import numpy as np

import dp_model
from dp_bringup.closed_loop import run_closed_loop
from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
from dp_nmpc import RtiController, load_config
from dp_reference.reference_file import load_shipped_reference


def ipopt_baseline(ctrl: RtiController):
    """nlpsol IPOPT of the controller's OCP (multiple shooting, same model and weights)."""
    cfg = ctrl.config
    N, nu, act = cfg.horizon, ctrl.nu, ctrl.active
    p = ctrl.params.to_vector()
    E = np.zeros((2, nu))
    for c, j in enumerate(act):
        E[j, c] = 1.0
    X = ca.SX.sym("X", 4, N + 1)
    U = ca.SX.sym("U", nu, N)
    S = ca.SX.sym("S", 2, N)            # slacks, spec form: s >= 0 on both sides folded into one
    x0 = ca.SX.sym("x0", 4)
    xr = ca.SX.sym("xr", 4, N + 1)
    ur = ca.SX.sym("ur", nu, N)
    W = ca.SX.sym("W", 16)              # terminal weight
    Q = np.diag(cfg.Q)
    R = np.diag(np.asarray(cfg.R)[act])
    J = 0
    g = [X[:, 0] - x0]
    lbg, ubg = [0.0] * 4, [0.0] * 4
    for k in range(N):
        xk = X[:, k]
        for _ in range(cfg.rk4_substeps):
            xk = dp_model.rk4_expr(xk, E @ U[:, k], cfg.node_dt_s / cfg.rk4_substeps, p,
                                   cfg.model_coulomb_eps_rad_s)
        g.append(X[:, k + 1] - xk)
        lbg += [0.0] * 4
        ubg += [0.0] * 4
        e = X[:, k + 1] - xr[:, k + 1]
        e = ca.vertcat(dp_model.wrap_angle(e[0]), dp_model.wrap_angle(e[1]), e[2:])
        Wk = ca.reshape(W, 4, 4) if k == N - 1 else Q
        J += 0.5 * ca.mtimes([e.T, Wk, e])
        eu = U[:, k] - ur[:, k]
        J += 0.5 * ca.mtimes([eu.T, R, eu])
        J += ca.sum1(cfg.slack_Z / 2 * S[:, k] ** 2 + cfg.slack_z * S[:, k])
        for i in range(2):
            g.append(X[2 + i, k + 1] - S[i, k])
            lbg.append(-ca.inf)
            ubg.append(cfg.velocity_max_rad_s)
            g.append(X[2 + i, k + 1] + S[i, k])
            lbg.append(-cfg.velocity_max_rad_s)
            ubg.append(ca.inf)
    w = ca.vertcat(ca.vec(X), ca.vec(U), ca.vec(S))
    par = ca.vertcat(x0, ca.vec(xr), ca.vec(ur), W)
    solver = ca.nlpsol("baseline", "ipopt", {"x": w, "p": par, "f": J, "g": ca.vertcat(*g)},
                       {"print_time": False, "ipopt": {"print_level": 0, "sb": "yes",
                                                       "warm_start_init_point": "yes"}})
    ub = np.asarray(cfg.torque_upper())[act]
    lbw = np.concatenate([np.full(4 * (N + 1), -np.inf), np.tile(-ub, N), np.zeros(2 * N)])
    ubw = np.concatenate([np.full(4 * (N + 1), np.inf), np.tile(ub, N), np.full(2 * N, np.inf)])
    return solver, lbw, ubw, np.asarray(lbg), np.asarray(ubg)


def percentiles(a_s: np.ndarray) -> str:
    a = a_s * 1e3
    return (f"mean {a.mean():.4f} SD {a.std():.4f} p50 {np.median(a):.4f} "
            f"p99 {np.percentile(a, 99):.4f} max {a.max():.4f} ms")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", nargs="+", default=["pendubot", "acrobot"])
    ap.add_argument("--baseline-every", type=int, default=40,
                    help="solve the IPOPT baseline at every k-th closed-loop state")
    ap.add_argument("--nmpc", type=json.loads, default={},
                    help="JSON object of NmpcConfig overrides over the robot file's")
    args = ap.parse_args()
    params = dp_model.load_shipped()
    for robot in args.robots:
        ref = load_shipped_reference(robot, "compliant", params)
        cfg = load_config(robot, "compliant", **args.nmpc)
        ctrl = RtiController(params, ref.X, ref.U, ref.dt, cfg)
        plant = SimPlant(SimPlantConfig.from_yaml(robot=robot), params)
        gc.collect()
        gc.freeze()
        gc.disable()
        try:
            log = run_closed_loop(plant, ctrl, ref.X.shape[1] * ref.dt)
        finally:
            gc.enable()
            gc.unfreeze()
        e1, e2 = log.final_error()
        print(f"\n== {robot} compliant, {len(log.t)} updates at {1 / cfg.control_period_s:.0f} Hz"
              f" (QP: {ctrl.layout.nv} variables, {ctrl.layout.nc} rows, {cfg.qp_solver})")
        print(f"  closed loop: final |q1-pi| {e1:.4f} rad, |q2| {e2:.4f} rad, exception "
              f"{log.exception}, failed solves {int((log.status != 0).sum())}/{len(log.t)}")
        print(f"  RTI total per update    : {percentiles(log.solve_time_s)}")
        print(f"  RTI feedback phase      : {percentiles(log.feedback_time_s)}")
        # Baseline at a subsample of the same states (warm-started along the trajectory).
        solver, lbw, ubw, lbg, ubg = ipopt_baseline(ctrl)
        N = cfg.horizon
        w0 = None
        times, fails = [], 0
        for k in range(0, len(log.t), args.baseline_every):
            xr, ur, Wt = ctrl.horizon_reference(log.t[k] - log.t[0])
            par = np.concatenate([log.x_est[k], xr.ravel(order="F"), ur.ravel(order="F"),
                                  Wt.ravel(order="F")])
            if w0 is None:
                w0 = np.concatenate([xr.ravel(order="F"), ur.ravel(order="F"), np.zeros(2 * N)])
            t_start = time.perf_counter()
            sol = solver(x0=w0, p=par, lbx=lbw, ubx=ubw, lbg=lbg, ubg=ubg)
            times.append(time.perf_counter() - t_start)
            fails += int(not solver.stats()["success"])
            w0 = np.array(sol["x"]).ravel()
        times = np.asarray(times)
        print(f"  IPOPT nlpsol baseline   : {percentiles(times)} over {len(times)} states, "
              f"{fails} not converged")
        ratio = times.mean() / log.solve_time_s.mean()
        print(f"  speed-up (mean IPOPT / mean RTI update): {ratio:.0f}x")


if __name__ == "__main__":
    main()
