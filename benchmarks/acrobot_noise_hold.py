"""Why the acrobot's upright hold is lost under torque noise: an LQR hold with the true state.

Usage: ``python benchmarks/acrobot_noise_hold.py [--seconds 10] [--seed 0] [--noise-sweep | --damping-sweep |
--nmpc-hold [--nmpc JSON] [--seeds 6]]``

A discrete LQR (the NMPC's stage weights Q, R) on the friction-free linearisation of the
shipped cell-203 model at upright holds the acrobot with the *true* state (no estimator, no
delay) against white torque noise on the elbow (one draw per 2.5-ms period), on four plants:
Coulomb friction off, on the elbow only, on the passive shoulder only, on both (the elbow's is
cancelled by feed-forward, as the NMPC's model does). Prints the state's SD over the second
half of the run, the largest |q1 - pi| there and the share of its samples inside the robustness
box. ``--noise-sweep``: the friction-free plant over the torque-noise family's 0-20 mN m, whose
mean share is what a perfect hold would score there on the final-state test (the light elbow is
kicked between samples). ``--damping-sweep``: the linearisation with extra viscous damping b on the
passive shoulder (what its Coulomb friction is, near rest, to a small oscillation): each
unstable mode's rate and controllability (PBH: |w' B| of its left eigenvector w), the b = 0
LQR's closed-loop spectral radius, and the static gain that minimises the worst spectral
radius over all b of the sweep. ``--nmpc-hold``: the shipped NMPC's own hold
(the RTI ``dp-bringup sim`` builds, its reference clock in the upright hold, ``--nmpc``
overrides) on the shipped SimPlant with the true state (velocity noise and lag off, the one
period of command latency kept), from upright at rest over the torque-noise family's values:
the share of samples inside the box over the last 80 % of each run (a platform exception ends
a run; the rest counts as outside) and the exceptions. Decision records:
docs/decisions/0027-settle-timeout.md, docs/decisions/0035-acrobot-shoulder-damping.md,
docs/decisions/0046-acrobot-nmpc-hold-under-torque-noise.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import scipy.linalg as sl
import scipy.optimize as so

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import dp_model  # noqa: E402
from dp_bringup.robustness import BOX  # noqa: E402
from dp_model import rk4_step  # noqa: E402
from dp_model.robots import MAIN_TORQUE_LIMIT_NM  # noqa: E402

PERIOD_S = 0.0025
SUBSTEPS = 5
UPRIGHT = np.array([np.pi, 0.0, 0.0, 0.0])
Q = np.diag([120.0, 50.0, 2.0, 2.0])     # dp_nmpc.config.NmpcConfig.Q
R = 0.05


def _step(x: np.ndarray, u_elbow: float, p: np.ndarray) -> np.ndarray:
    for _ in range(SUBSTEPS):
        x = np.asarray(rk4_step(x, np.array([0.0, u_elbow]), PERIOD_S / SUBSTEPS, p)).ravel()
    return x


def linearisation(params: dp_model.BaseParams, b1_extra: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(A (4, 4), B (4, 1)) of one period at upright, Coulomb friction off, ``b1_extra``
    N m s/rad of viscous damping added on the shoulder."""
    p = params.scaled(cf1=0.0, cf2=0.0).to_vector()
    p[6] += b1_extra                     # b1: BaseParams.to_vector's order P1..P6, b1, b2, ...
    e = 1e-6
    A = np.column_stack([(_step(UPRIGHT + e * v, 0.0, p) - _step(UPRIGHT - e * v, 0.0, p)) / (2 * e)
                         for v in np.eye(4)])
    B = ((_step(UPRIGHT, e, p) - _step(UPRIGHT, -e, p)) / (2 * e)).reshape(4, 1)
    return A, B


def lqr_gain(params: dp_model.BaseParams) -> np.ndarray:
    """(4,) gain of u = -K (x - upright) on the friction-free discrete linearisation."""
    A, B = linearisation(params)
    S = sl.solve_discrete_are(A, B, Q, np.array([[R]]))
    return np.linalg.solve(R + B.T @ S @ B, B.T @ S @ A).ravel()


def unstable_modes(A: np.ndarray, B: np.ndarray) -> list[tuple[float, float]]:
    """(rate 1/s, |w' B| with w the unit left eigenvector) of each mode outside the unit circle."""
    lam, W = np.linalg.eig(A.T)
    return [(float(np.log(abs(lam[i])) / PERIOD_S), float(abs(W[:, i] @ B[:, 0]) / np.linalg.norm(W[:, i])))
            for i in np.argsort(-np.abs(lam)) if abs(lam[i]) > 1.0]


def spectral_radius(A: np.ndarray, B: np.ndarray, K: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(A - B @ K[None]))))


def damping_sweep(params: dp_model.BaseParams) -> int:
    """Print the ``--damping-sweep`` table (module docstring)."""
    bs = (0.0, 0.001, 0.002, 0.003, 0.0035, 0.005, 0.01, 0.02, params.cf1 / 0.05, 0.05)
    K = lqr_gain(params)
    mats = [linearisation(params, b) for b in bs]
    print(f"acrobot at upright, extra shoulder damping b; b = 0 LQR K = {np.round(K, 3).tolist()}")
    print(f"{'b N m s/rad':>11s} {'unstable modes: rate 1/s (|w^T B|)':>44s} {'rho(A - B K)':>12s}")
    for b, (A, B) in zip(bs, mats, strict=True):
        modes = "  ".join(f"{r:6.2f} ({c:.3f})" for r, c in unstable_modes(A, B))
        print(f"{b:11.4f} {modes:>44s} {spectral_radius(A, B, K):12.4f}")
    # where the slow mode loses its input: the minimum of |w' B| between the sweep's neighbours
    slow = so.minimize_scalar(lambda b: unstable_modes(*linearisation(params, b))[-1][1],
                              bounds=(0.002, 0.005), method="bounded")
    rate = unstable_modes(*linearisation(params, slow.x))[-1][0]
    print(f"slow mode uncontrollable at b = {slow.x:.5f} N m s/rad (|w^T B| {slow.fun:.1e}, "
          f"rate {rate:.2f} 1/s, i.e. {np.exp(rate * PERIOD_S):.4f} per period); the Coulomb "
          f"friction's smoothed band is {params.cf1 / 0.05:.3f} N m s/rad, and a slip of velocity "
          f"amplitude a acts as about 4 cf1 / (pi a): {slow.x:.4f} at a = "
          f"{4 * params.cf1 / (np.pi * slow.x):.2f} rad/s")
    worst = lambda k: max(spectral_radius(A, B, k) for A, B in mats)  # noqa: E731
    r = so.minimize(worst, K, method="Nelder-Mead", options={"maxiter": 4000, "xatol": 1e-7, "fatol": 1e-9})
    print(f"best static gain over the sweep: K = {np.round(r.x, 3).tolist()}, worst spectral radius "
          f"{r.fun:.4f} (b = 0 LQR: {worst(K):.4f}); no gain is stable at every b")
    return 0


def hold(params: dp_model.BaseParams, K: np.ndarray, noise_nm: float, seconds: float,
         rng: np.random.Generator) -> tuple[np.ndarray, float, float]:
    """(SD (4,) of x - upright over the second half, max |q1 - pi| there, share of its samples
    inside the robustness box) of one LQR hold."""
    p = params.to_vector()
    cf2 = params.cf2
    x = UPRIGHT + np.array([0.01, 0.0, 0.0, 0.0])
    n = int(round(seconds / PERIOD_S))
    xs = np.empty((n, 4))
    for k in range(n):
        u = -K @ (x - UPRIGHT) + cf2 * np.tanh(x[3] / 0.05)   # the elbow's Coulomb cancelled
        u = float(np.clip(u, -MAIN_TORQUE_LIMIT_NM, MAIN_TORQUE_LIMIT_NM))
        x = _step(x, u + noise_nm * float(rng.standard_normal()), p)
        xs[k] = x - UPRIGHT
    half = xs[n // 2:]
    inside = np.all(np.abs(half) < np.array(BOX), axis=1)
    return half.std(axis=0), float(np.abs(half[:, 0]).max()), float(inside.mean())


def nmpc_hold(overrides: dict, seeds: int, seconds: float) -> int:
    """Print the ``--nmpc-hold`` table (module docstring)."""
    from dp_bringup.robustness import _box_error
    from dp_hardware_bridge.lockstep import PerfectEstimator, run_lockstep
    from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
    from dp_nmpc.config import load_config
    from dp_nmpc.rti import RtiController

    params = dp_model.load_shipped()
    cfg = load_config("acrobot", "compliant", **overrides)
    n_ref = int(round(1.0 / cfg.node_dt_s)) + cfg.horizon + 1
    X = np.tile(UPRIGHT[:, None], (1, n_ref))
    U = np.zeros((2, n_ref - 1))
    n = int(round(seconds / PERIOD_S))
    print(f"acrobot NMPC hold, true state, from upright at rest; overrides {overrides or 'none'}; "
          f"{seeds} seeds x {seconds:g} s")
    print(f"{'noise mN m':>10s} {'in box':>7s} {'exceptions':>10s} {'SD q1, q2, dq1, dq2 (last seed)':>36s}")
    shares = []
    for sigma in np.linspace(0.0, 0.02, 21)[::2]:
        inside, exc = [], 0
        for seed in range(seeds):
            pc = SimPlantConfig.from_yaml(robot="acrobot", seed=seed, torque_noise_nm=float(sigma),
                                          initial_state=UPRIGHT.tolist(), velocity_noise_rad_s=0.0,
                                          velocity_lag_s=0.0)
            plant = SimPlant(pc, params)
            ctrl = RtiController(params, X, U, cfg.node_dt_s, cfg)
            ctrl.t0 = -1.0                         # the reference clock is in the upright hold
            log = run_lockstep(plant, ctrl, seconds, PerfectEstimator())
            ok = np.zeros(n, bool)
            ok[:len(log.t)] = np.all(_box_error(log.x_true) < np.array(BOX), axis=1)
            inside.append(ok[n // 5:].mean())
            exc += plant.exception is not None
            sd = np.std(log.x_true[len(log.t) // 5:] - UPRIGHT, axis=0)
        shares.append(float(np.mean(inside)))
        sd_text = np.array2string(sd, precision=3)
        print(f"{sigma * 1e3:10.0f} {shares[-1]:7.3f} {exc:>6d} of {seeds} {sd_text:>30s}")
    print(f"mean share over these values: {np.mean(shares):.3f}")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise-sweep", action="store_true",
                    help="the friction-free plant over the torque-noise family's 0-20 mN m: the share "
                         "of samples inside the box is the chance that a perfect hold passes the "
                         "final-state test")
    ap.add_argument("--damping-sweep", action="store_true",
                    help="controllability and stability of the upright against viscous damping on the "
                         "passive shoulder (decision 0035)")
    ap.add_argument("--nmpc-hold", action="store_true",
                    help="the shipped NMPC's hold with the true state over 0, 2, ..., 20 mN m")
    ap.add_argument("--nmpc", type=json.loads, default={}, help="JSON object of NmpcConfig overrides")
    ap.add_argument("--seeds", type=int, default=6, help="--nmpc-hold: runs per noise level")
    a = ap.parse_args(argv)
    P = dp_model.load_shipped()
    if a.damping_sweep:
        return damping_sweep(P)
    if a.nmpc_hold:
        if a.seeds < 1:
            ap.error("--seeds must be at least 1")
        return nmpc_hold(a.nmpc, a.seeds, a.seconds)
    K = lqr_gain(P)
    rng = np.random.default_rng(a.seed)
    print(f"acrobot LQR hold, true state, K = {np.round(K, 3).tolist()}")
    print(f"{'plant Coulomb friction':>24s} {'noise mN m':>10s} {'SD q1, q2 (rad), dq1, dq2 (rad/s)':>36s}"
          f" {'max|q1-pi|':>10s} {'in box':>7s}")
    plants = {"none": P.scaled(cf1=0.0, cf2=0.0), "elbow only": P.scaled(cf1=0.0),
              "shoulder only": P.scaled(cf2=0.0), "both (shipped)": P}
    rows = ([("none", n / 1e3) for n in range(0, 21)] if a.noise_sweep
            else [(name, noise) for name in plants for noise in (0.0, 0.01, 0.02)])
    shares = []
    for name, noise in rows:
        sd, peak, share = hold(plants[name], K, noise, a.seconds, rng)
        shares.append(share)
        print(f"{name:>24s} {noise * 1e3:10.0f} {np.array2string(sd, precision=4):>36s} {peak:10.3f}"
              f" {share:7.3f}")
    if a.noise_sweep:
        print(f"mean share in the box over the family's 21 values: {np.mean(shares):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
