"""Validation metrics of the spec ("Validation Metrics") on measured trajectories.

- one-step RK4 prediction of x[k+1] from measured (x[k], tau[k], dt[k]): absolute errors,
  angles wrapped, pooled over samples and joints: angle median / p95 (deg), velocity p95 (rad/s);
- angle-error p95 at prediction horizons (0.20, 0.35, 0.40, 0.60 s): simulations re-anchored
  at every measured sample, run over the measured steps until the horizon is reached;
- full-rollout RMSE per joint (deg): open-loop from the first sample with measured torques
  and steps (one RK4 step per measured step).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from dp_model import BaseParams, rk4_step, rollout, wrap_angle

from .trajectory import Trajectory

HORIZONS_S: tuple[float, ...] = (0.20, 0.35, 0.40, 0.60)


@dataclass
class Validation:
    """Metrics of one trajectory (degrees for angles, rad/s for velocities)."""

    name: str
    n_transitions: int
    one_step_angle_median_deg: float
    one_step_angle_p95_deg: float
    one_step_velocity_p95_rad_s: float
    horizon_angle_p95_deg: dict[str, float]
    rollout_rmse_deg: list[float]
    rollout: np.ndarray

    def to_json(self) -> dict[str, Any]:
        return {"bag": self.name, "n_transitions": self.n_transitions,
                "one_step_angle_median_deg": self.one_step_angle_median_deg,
                "one_step_angle_p95_deg": self.one_step_angle_p95_deg,
                "one_step_velocity_p95_rad_s": self.one_step_velocity_p95_rad_s,
                "horizon_angle_p95_deg": self.horizon_angle_p95_deg,
                "rollout_rmse_deg": self.rollout_rmse_deg}


def one_step_errors(traj: Trajectory, params: BaseParams) -> tuple[np.ndarray, np.ndarray]:
    """Absolute one-step errors: angles (N-1, 2) rad wrapped, velocities (N-1, 2) rad/s."""
    x = traj.x
    pred = rk4_step(x[:-1], traj.tau[:-1], traj.dt, params)
    return np.abs(wrap_angle(pred[:, :2] - x[1:, :2])), np.abs(pred[:, 2:] - x[1:, 2:])


def horizon_errors(traj: Trajectory, params: BaseParams, horizon_s: float) -> np.ndarray:
    """Wrapped absolute angle errors (m, 2) rad after ``horizon_s`` from every start sample.

    All starts are integrated as one batch; each start stops at the first measured sample at
    or beyond ``t[start] + horizon_s`` (starts without such a sample are skipped).
    """
    t = traj.t
    ends = np.searchsorted(t, t + horizon_s - 1e-9, side="left")
    starts = np.flatnonzero(ends < traj.n_samples)
    if starts.size == 0:
        return np.zeros((0, 2))
    ends = ends[starts]
    x = traj.x[starts].copy()
    steps = ends - starts
    dt = np.diff(t)
    for j in range(int(steps.max())):
        active = steps > j
        k = starts[active] + j
        x[active] = rk4_step(x[active], traj.tau[k], dt[k], params).reshape(-1, 4)
    return np.abs(wrap_angle(x[:, :2] - traj.q[ends]))


def rollout_rmse(traj: Trajectory, params: BaseParams) -> tuple[np.ndarray, np.ndarray]:
    """(RMSE (2,) deg of the open-loop rollout, rollout states (N, 4))."""
    xs = rollout(traj.x[0], traj.tau[:-1], traj.dt, params)
    err = wrap_angle(xs[:, :2] - traj.q)
    return np.degrees(np.sqrt(np.mean(err**2, axis=0))), xs


def validate_trajectory(traj: Trajectory, params: BaseParams,
                        horizons: tuple[float, ...] = HORIZONS_S) -> Validation:
    ang, vel = one_step_errors(traj, params)
    hz = {f"{h:.2f}": float(np.degrees(np.percentile(horizon_errors(traj, params, h), 95)))
          if traj.duration_s > h else float("nan") for h in horizons}
    rmse, xs = rollout_rmse(traj, params)
    return Validation(name=traj.name, n_transitions=traj.n_transitions,
                      one_step_angle_median_deg=float(np.degrees(np.median(ang))),
                      one_step_angle_p95_deg=float(np.degrees(np.percentile(ang, 95))),
                      one_step_velocity_p95_rad_s=float(np.percentile(vel, 95)),
                      horizon_angle_p95_deg=hz, rollout_rmse_deg=[float(v) for v in rmse],
                      rollout=xs)


def pooled_one_step(trajs: list[Trajectory], params: BaseParams) -> dict[str, float]:
    """One-step metrics pooled over several trajectories (the spec's fitting/validation sets)."""
    errs = [one_step_errors(t, params) for t in trajs]
    ang = np.concatenate([e[0] for e in errs])
    vel = np.concatenate([e[1] for e in errs])
    return {"n_transitions": int(ang.shape[0]),
            "angle_median_deg": float(np.degrees(np.median(ang))),
            "angle_p95_deg": float(np.degrees(np.percentile(ang, 95))),
            "velocity_p95_rad_s": float(np.percentile(vel, 95))}


def plot_validation(trajs: list[Trajectory], results: list[Validation], path: str) -> str:
    """Measured (black) vs open-loop simulated (green) angles, one row per trajectory (Fig. 1)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(trajs), 2, figsize=(10, 2.6 * len(trajs)), squeeze=False)
    for row, (tr, res) in enumerate(zip(trajs, results, strict=True)):
        for j in range(2):
            ax = axes[row, j]
            ax.plot(tr.t, tr.q[:, j], "k-", lw=1.0, label="measured")
            ax.plot(tr.t, res.rollout[:, j], "g-", lw=1.0, label="simulated")
            ax.set_title(f"{tr.name}: q{j + 1}, RMSE {res.rollout_rmse_deg[j]:.2f} deg", fontsize=9)
            ax.set_xlabel("t [s]")
            ax.set_ylabel(f"q{j + 1} [rad]")
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
