"""How well the data determine the fitted parameters, and how much a rollout metric depends on them.

- ``jackknife``: leave-one-trajectory-out refits with the same configuration. The spread of
  the refits gives each parameter's jackknife standard error, an estimate of the sampling
  error of the whole fitting procedure, trajectories being the independent units. This is
  unlike the Fisher summary of ``fit``: that one is a local collinearity diagnostic of one
  objective, and it assumes independent residuals.
- ``perturbed_rollout_rmse``: the full-rollout RMSE at log-normal perturbations of a
  parameter vector. A chaotic rollout (a free swing through the elbow's whip) can move by
  degrees when a parameter changes by 1 %. A difference between two parameter sets smaller
  than that spread is not a difference in model quality.
"""

from __future__ import annotations

import math
import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from dp_model import NP, PARAM_NAMES, BaseParams, ParamsError

from .config import FitConfig
from .fit import SCALE_FLOOR
from .trajectory import SysidError, Trajectory

#: Fewest training trajectories for a jackknife (each refit leaves one out).
MIN_JACKKNIFE_TRAJECTORIES = 3


def jackknife_se(estimates: np.ndarray) -> np.ndarray:
    """Jackknife standard error of each column: sqrt((n - 1) / n * sum_i (theta_i - mean)^2).

    ``estimates`` (n, k): one row per leave-one-out estimate.
    """
    est = np.asarray(estimates, dtype=float)
    n = est.shape[0]
    if n < 2:
        raise SysidError(f"jackknife: needs at least 2 leave-one-out estimates, got {n}")
    dev = est - est.mean(axis=0)
    return np.sqrt((n - 1) / n * np.sum(dev * dev, axis=0))


@dataclass
class Jackknife:
    """Leave-one-trajectory-out refits: ``params[i]`` is the fit without ``left_out[i]``."""

    left_out: list[str]
    params: np.ndarray
    fit_time_s: float

    @property
    def se(self) -> np.ndarray:
        """(12,) jackknife standard errors in SI units (PARAM_NAMES order)."""
        return jackknife_se(self.params)

    def rollout_rmse(self, trajs: list[Trajectory]) -> np.ndarray:
        """(n refits, len(trajs), 2) full-rollout RMSE (deg) of each refit on ``trajs``."""
        from .validate import rollout_rmse

        return np.array([[rollout_rmse(tr, BaseParams.from_vector(p))[0] for tr in trajs]
                         for p in self.params]).reshape(len(self.params), len(trajs), 2)

    def to_json(self, estimate: BaseParams) -> dict[str, Any]:
        """Standard errors, absolute and relative to ``estimate`` (the all-data fit; relative
        only where the estimate is at least ``fit.SCALE_FLOOR``)."""
        p = estimate.to_vector()
        se = self.se
        return {"n": len(self.left_out), "left_out": list(self.left_out),
                "se": {n: float(s) for n, s in zip(PARAM_NAMES, se, strict=True)},
                # null where the estimate is below the fit's scale floor (a friction term at its
                # zero bound: a relative error means nothing there; se gives the absolute one)
                "relative_se": {n: (float(s / abs(v)) if abs(v) >= floor else None)
                                for n, s, v, floor in zip(PARAM_NAMES, se, p, SCALE_FLOOR, strict=True)},
                "fit_time_s": round(self.fit_time_s, 3),
                "refits": [{"left_out": nm, **{k: float(v) for k, v in zip(PARAM_NAMES, row, strict=True)}}
                           for nm, row in zip(self.left_out, self.params, strict=True)],
                "note": "leave-one-trajectory-out refits with the same fit config; the standard "
                        "error of the fitting procedure under resampling of trajectories (not a "
                        "Fisher bound, not a confidence interval of a Gaussian model)"}


def _fit_without(trajs: list[Trajectory], i: int, init: BaseParams, cfg: FitConfig,
                 extra_inits: list[BaseParams] | None) -> np.ndarray:
    from .fit import fit

    rest = [t for k, t in enumerate(trajs) if k != i]
    return fit(rest, init, cfg, progress=False, extra_inits=extra_inits).params.to_vector()


def jackknife(trajs: list[Trajectory], init: BaseParams, cfg: FitConfig, jobs: int = 1,
              progress: bool = True, extra_inits: list[BaseParams] | None = None) -> Jackknife:
    """Refit (``fit`` with ``init``, ``cfg`` and ``extra_inits``, silently) once per trajectory
    without it; ``jobs`` > 1 runs the refits in child processes."""
    import time

    if len(trajs) < MIN_JACKKNIFE_TRAJECTORIES:
        raise SysidError(f"jackknife: needs at least {MIN_JACKKNIFE_TRAJECTORIES} training "
                         f"trajectories (one is left out per refit), got {len(trajs)}")
    if jobs < 1:
        raise SysidError(f"jackknife: jobs must be >= 1, got {jobs}")
    names = [t.name for t in trajs]
    if len(set(names)) != len(names):
        raise SysidError(f"jackknife: training trajectories need distinct names, got {names}")
    cfg = replace(cfg, print_level=0)
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(trajs), desc="jackknife", unit="fit")
    rows: list[np.ndarray] = []
    if jobs == 1:
        for i in range(len(trajs)):
            rows.append(_fit_without(trajs, i, init, cfg, extra_inits))
            if bar is not None:
                bar.update(1)
    else:
        # spawn: a forked child would inherit CasADi's JIT state and the parent's threads.
        with ProcessPoolExecutor(min(jobs, len(trajs)), mp_context=mp.get_context("spawn")) as pool:
            futs = [pool.submit(_fit_without, trajs, i, init, cfg, extra_inits)
                    for i in range(len(trajs))]
            for f in futs:
                rows.append(f.result())
                if bar is not None:
                    bar.update(1)
    if bar is not None:
        bar.close()
    return Jackknife(left_out=names, params=np.array(rows), fit_time_s=time.perf_counter() - t0)


def perturbed_params(params: BaseParams, spread: float, draws: int, seed: int = 0) -> np.ndarray:
    """(draws, 12): params x exp(N(0, spread^2)), independently per parameter and draw."""
    if not (math.isfinite(spread) and spread >= 0):
        raise SysidError(f"perturbation: spread must be a finite number >= 0, got {spread}")
    if draws < 1:
        raise SysidError(f"perturbation: draws must be >= 1, got {draws}")
    rng = np.random.default_rng(seed)
    return params.to_vector()[None, :] * np.exp(rng.normal(0.0, spread, (draws, NP)))


def perturbed_rollout_rmse(trajs: list[Trajectory], params: BaseParams, spread: float = 0.01,
                           draws: int = 200, seed: int = 0) -> np.ndarray:
    """(draws, len(trajs), 2) full-rollout RMSE (deg) at ``perturbed_params`` (NaN where a draw
    is not a valid parameter set)."""
    from .validate import rollout_rmse

    out = np.full((draws, len(trajs), 2), np.nan)
    for d, p in enumerate(perturbed_params(params, spread, draws, seed)):
        try:
            bp = BaseParams.from_vector(p)
        except ParamsError:
            continue
        for j, tr in enumerate(trajs):
            out[d, j] = rollout_rmse(tr, bp)[0]
    return out


def percentiles(values: np.ndarray, qs: tuple[float, ...] = (10, 50, 90)) -> dict[str, list[float]]:
    """{"p10": [q1, q2], ...} over the first axis of (n, 2) values, NaN rows ignored."""
    return {f"p{q:g}": [float(v) for v in np.nanpercentile(values, q, axis=0)] for q in qs}


__all__ = ["Jackknife", "jackknife", "jackknife_se", "perturbed_params", "perturbed_rollout_rmse",
           "percentiles", "MIN_JACKKNIFE_TRAJECTORIES"]
