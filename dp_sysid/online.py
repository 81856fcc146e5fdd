"""Online identification: the spec's re-anchored RK4 fit on a controller's own closed-loop log.

The log's states are the estimator's (velocities noisy and filtered with the controller's own,
wrong, model), so every window's initial state is estimated too (``free_anchors``); the command
delay of the cell is unknown, so the fit is repeated for each candidate delay and the lowest
cost wins; windows the fitted model cannot explain (a push, an organizer reset) are dropped as
outliers and the fit repeated.  Used by ``dp_nmpc.commissioning``; no rclpy.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from dp_model import BaseParams


class OnlineFitSettings(Protocol):
    """What ``identify`` reads (``dp_nmpc.adaptive.AdaptationConfig`` holds the values)."""

    window_s: float              # re-anchored window length, s
    moving_rad_s: float          # a window counts only if some |dq| exceeds this
    latency_steps: tuple[int, ...]   # command delays tried, in updates
    outlier_factor: float        # windows with MSE above this x the median are dropped
    fit_max_iter: int            # IPOPT iterations per fit (no trf fallback)
    max_windows: int             # windows per fit, spread evenly over the log
    free_anchors: bool           # estimate each window's initial state too
    free_anchor_delays: int      # delays (best by the anchored cost) refitted with free anchors
    fit_max_substep_s: float     # RK4 substep of the fit (stiff friction at rest)


@dataclass
class Identification:
    """Result of ``identify``: the fitted model, the chosen command delay and the fit costs."""

    params: BaseParams
    latency_steps: int
    cost: float              # per-transition cost of the identified model (kept windows)
    cost_current: float      # the same for the model the controller had
    windows: int
    dropped: int
    fit_time_s: float


def _windows(t: np.ndarray, x: np.ndarray, u: np.ndarray, shift: int, length: int,
             moving: float) -> list[Any]:
    """The log cut into ``length``-step Trajectories, commands delayed by ``shift`` updates."""
    from .trajectory import Trajectory

    us = np.vstack([np.zeros((shift, 2)), u[:len(u) - shift]]) if shift else u
    out = []
    for s in range(shift, len(t) - length, length):
        sl = slice(s, s + length + 1)
        xs = x[sl]
        if not np.isfinite(xs).all() or np.abs(xs[:, 2:]).max() < moving:
            continue
        dt = np.diff(t[sl])
        if dt.min() <= 0 or dt.max() > 5 * np.median(dt):
            continue                                   # a gap in the log: no window across it
        out.append(Trajectory(t=t[sl].copy(), q=xs[:, :2].copy(), dq=xs[:, 2:].copy(),
                              tau=us[sl].copy(), meta={"name": f"w{s}"}))
    return out


def identify(t: np.ndarray, x: np.ndarray, u: np.ndarray, current: BaseParams,
             config: OnlineFitSettings) -> Identification | None:
    """Fit the 12 base parameters to a closed-loop log (t (n,), x (n, 4), u (n, 2)).

    None when the log has too few moving windows for a fit.
    """
    from .config import load_fit_config
    from .fit import fit, window_objective

    t0 = time.perf_counter()
    period = float(np.median(np.diff(t)))
    length = max(int(round(config.window_s / period)), 10)
    cfg = load_fit_config(print_level=0, window_steps=length, refine_window_steps=0,
                          velocity_lag_s=0.0, max_substep_s=config.fit_max_substep_s,
                          rest_velocity_rad_s=0.0, min_tail_steps=length, starts=1,
                          max_iter=config.fit_max_iter, free_anchors=config.free_anchors,
                          fallback=False)
    # No link-length prior online: the simulated cells derive from the spec's cell-203 parameters,
    # whose P2 / P5 imply l1 = 54.3 mm, not the hardware's 50 mm (the prior would bias P2 there).
    cfg = dataclasses.replace(cfg, link1_length_m=None)
    anchored = dataclasses.replace(cfg, free_anchors=False)
    fits: list[tuple[float, int, Any, list[Any]]] = []
    for shift in config.latency_steps:
        wins = _windows(t, x, u, int(shift), length, config.moving_rad_s)
        if len(wins) < 3:
            return None
        if len(wins) > config.max_windows:          # evenly over the log: cost grows with windows
            idx = np.unique(np.linspace(0, len(wins) - 1, config.max_windows).round().astype(int))
            wins = [wins[i] for i in idx]
        r = fit(wins, current, anchored, progress=False)
        fits.append((r.cost, int(shift), r.params, wins))
    fits.sort(key=lambda f: f[0])
    if cfg.free_anchors:
        # Free anchors cost ~10x an anchored fit: only the ``free_anchor_delays`` best delays by
        # the anchored cost get one (the best alone can be the wrong delay), each started from its
        # anchored fit (docs/decisions/0016-free-anchor-delays.md).
        best = fits[:config.free_anchor_delays]
        refined = [fit(wins, p0, cfg, progress=False) for _, _, p0, wins in best]
        fits = sorted(((r.cost, shift, r.params, wins) for r, (_, shift, _, wins)
                       in zip(refined, best, strict=True)), key=lambda f: f[0])
    _, shift, p, wins = fits[0]
    # Outliers: windows the fitted model cannot explain (an external push or reset).
    obj = window_objective(wins, cfg)
    mse = obj.trajectory_mse(p.to_vector())
    tot = np.array([float(np.sum(mse[w.name])) for w in wins])
    keep = [w for w, m in zip(wins, tot, strict=True) if m <= config.outlier_factor * np.median(tot)]
    if len(keep) < len(wins) and len(keep) >= 3:
        p = fit(keep, p, cfg, progress=False).params
    obj = window_objective(keep, cfg)
    return Identification(params=p, latency_steps=shift, cost=float(obj.cost(p.to_vector())),
                          cost_current=float(obj.cost(current.to_vector())), windows=len(keep),
                          dropped=len(wins) - len(keep), fit_time_s=time.perf_counter() - t0)


__all__ = ["Identification", "OnlineFitSettings", "identify"]
