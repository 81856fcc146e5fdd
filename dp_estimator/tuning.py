"""Choosing the estimator's noise and lag settings from recordings, by cross-validation (no ROS).

Procedure (``benchmarks/estimator_real.py`` runs it and prints the figures):

0. The SD of a reading's age (``kin_sigma_age_s``, one per sample for both joints) is measured,
   not searched: the maximum likelihood of the kinematic filter's innovations over
   ``AGE_ML_GRID`` (age SD with the jerk and position noises free; no gate, so that no sample
   leaves the likelihood) on all open-loop recordings (``age_sd_ml``). Steps 1-3 keep it fixed:
   their loss, a p95 against a 30-Hz smooth of the same positions, cannot see the readings'
   timing (decision 0050).
1. Every candidate of ``search_grid`` (``TUNING_GRID``: settings of the kinematic filter,
   ``method="kinematic"``, with the estimator's lag source) replays every open-loop recording; each
   gets the velocity error p95 against the zero-phase reference, pooled over samples and joints,
   and the same over fast motion (|dq_ref| > 10 rad/s), see ``dp_estimator.evaluation``.
2. A candidate's loss on a recording is log(p95 / raw p95) + log(fast p95 / raw fast p95) (the
   fast term only where the recording has fast motion): the improvement over the raw hardware
   velocity, in the same units on quiet and violent recordings.
3. Leave-one-recording-out: the settings scored on an open-loop recording are the minimiser of
   the mean loss over the *other* open-loop recordings; the closed-loop runs are never used
   for tuning and are scored with the minimiser over all open-loop recordings, which is also
   the shipped default of ``EstimatorConfig``.
4. The Kalman part's white acceleration (``sigma_acc_rad_s2``) by the same steps 1-3 over
   ``KALMAN_ACC_GRID``, the fused estimator replayed as shipped (``kalman_acc_scores``).

For ``method="kalman"`` (the kinematic filter is not used) steps 1-3 choose the Kalman filter's
white acceleration and its growth with speed, (``sigma_acc_rad_s2``, ``sigma_acc_fast_factor``)
over ``KALMAN_SCHEDULE_GRID`` (``kalman_schedule_scores``), with step 0's reading age as its
``sigma_age_s`` too: one age per reading, whichever filter reads it.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from .estimator import EstimatorConfig, fuse
from .kinematic import KinematicBank, replay_bank
from .noise import NoiseMonitor

#: Candidates of the kinematic filter: (kin_sigma_jerk, kin_sigma_q_rad, kin_sigma_t_s,
#: kin_hw_lag_s, kin_sigma_lag0_s, kin_lag_rate); kin_sigma_dq_hw_rad_s stays 1 (only the
#: noises' ratios matter). The lag is always estimated: fixed, the simulated swing-ups fail at
#: true lags away from the assumed one. With ``lag_source="filter"`` as a state with a prior of
#: 0.5-2 ms SD (``LAG_PRIORS``); with the regression kin_hw_lag_s is its prior and the
#: ``LAG_PRIORS`` fields have no effect (``search_grid``).
LAG_PRIORS: tuple[tuple[float, float], ...] = ((0.002, 0.0003), (0.001, 0.0001), (0.0005, 0.00005))
TUNING_GRID: tuple[tuple[float, float, float, float, float, float], ...] = tuple(
    (*k, *lp) for k in itertools.product(
        (1500.0, 3000.0, 6000.0), (0.003, 0.005, 0.01), (0.0, 0.0005, 0.001, 0.002),
        (0.0015, 0.002, 0.0025, 0.003))
    for lp in LAG_PRIORS)


#: Candidates of the Kalman part's model error as white acceleration (shoulder, elbow), rad/s^2.
KALMAN_ACC_GRID: tuple[tuple[float, float], ...] = tuple(
    itertools.product((2.0, 3.0, 5.0, 10.0), (5.0, 10.0, 15.0, 30.0)))


#: Candidates of ``method="kalman"``: (sigma_acc_rad_s2, sigma_acc_fast_factor).
KALMAN_SCHEDULE_GRID: tuple[tuple[tuple[float, float], float], ...] = tuple(itertools.product(
    ((2.0, 5.0), (5.0, 10.0), (10.0, 30.0)), (1.0, 2.0, 4.0, 8.0, 16.0)))


#: The ``EstimatorConfig`` fields of a ``TUNING_GRID`` candidate, in its order.
CANDIDATE_FIELDS = ("kin_sigma_jerk", "kin_sigma_q_rad", "kin_sigma_t_s", "kin_hw_lag_s",
                    "kin_sigma_lag0_s", "kin_lag_rate")


def search_grid(base: EstimatorConfig | None = None) -> tuple[tuple[float, ...], ...]:
    """The candidates steps 1-3 search for ``base``: ``TUNING_GRID``; with the regression's lag
    (``lag_source="regression"``) the lag-prior fields have no effect, so only the candidates
    with ``base``'s own (kin_sigma_lag0_s, kin_lag_rate) (a ValueError if there are none)."""
    b = base or EstimatorConfig()
    if b.lag_source == "filter":
        return TUNING_GRID
    grid = tuple(c for c in TUNING_GRID if (c[4], c[5]) == (b.kin_sigma_lag0_s, b.kin_lag_rate))
    if not grid:
        raise ValueError(f"search_grid: (kin_sigma_lag0_s, kin_lag_rate) = ({b.kin_sigma_lag0_s}, "
                         f"{b.kin_lag_rate}) is none of LAG_PRIORS {LAG_PRIORS}")
    return grid


def candidate_config(candidate: Sequence[float], base: EstimatorConfig | None = None) -> EstimatorConfig:
    """``base`` (default ``EstimatorConfig()``) with one candidate's kinematic settings."""
    return replace(base or EstimatorConfig(),
                   **{f: float(v) for f, v in zip(CANDIDATE_FIELDS, candidate, strict=True)})


def grid_velocities(t: np.ndarray, q: np.ndarray, dq_hw: np.ndarray,
                    grid: Sequence[Sequence[float]] = TUNING_GRID,
                    base: EstimatorConfig | None = None,
                    dq_kalman: np.ndarray | None = None) -> np.ndarray:
    """Velocity estimates (C, N, 2) of every candidate on one recording, all at once (the
    estimator's own filter code, ``KinematicBank``, with C rows); with ``dq_kalman`` (N, 2),
    the Kalman filter's output on the same recording, the ``fused`` method's estimates."""
    b = base or EstimatorConfig()
    g = np.asarray(grid, dtype=float)
    regress = b.lag_source == "regression"     # the lag from the regression, as the estimator
    bank = KinematicBank(g[:, 0], g[:, 1], g[:, 2], b.kin_sigma_dq_hw_rad_s, g[:, 3],
                         gate=b.gate_sigma, reset_rad=b.reset_innovation_rad,
                         lag_rate=0.0 if regress else g[:, 5], sigma_lag0=0.0 if regress else g[:, 4],
                         max_lag_s=b.max_lag_s, sigma_age=b.kin_sigma_age_s)
    noise = NoiseMonitor(b.noise_window) if b.adapt_dq_hw_noise else None
    v = replay_bank(bank, t, q, dq_hw, b.gap_s, noise, b.dq_hw_noise_ref_rad_s,
                    lag_priors=g[:, 3] if regress else None)
    return v if dq_kalman is None else fuse(dq_kalman[None], v, b.fuse_speed_rad_s)


#: Step 0's candidates: (kin_sigma_jerk, kin_sigma_q_rad, kin_sigma_age_s).
AGE_ML_GRID: tuple[tuple[float, float, float], ...] = tuple(itertools.product(
    (375.0, 750.0, 1500.0, 3000.0, 6000.0), (0.0001, 0.0003, 0.001, 0.003, 0.01),
    (0.0, 0.0005, 0.00075, 0.001, 0.00125, 0.0015, 0.002)))


def age_loglik(recordings: Sequence[object], base: EstimatorConfig | None = None,
               grid: Sequence[Sequence[float]] = AGE_ML_GRID) -> np.ndarray:
    """(R, C) log likelihood of the kinematic filter's innovations, per recording (``Recording``:
    t, q, dq) and ``grid`` candidate, the rest of the filter as ``base`` with its lag prior, no
    gate and no reset; a gap re-initialises and starts anew."""
    b = base or EstimatorConfig()
    g = np.asarray(grid, dtype=float)
    out = np.zeros((len(recordings), len(g)))
    for i, rec in enumerate(recordings):
        bank = KinematicBank(g[:, 0], g[:, 1], 0.0, b.kin_sigma_dq_hw_rad_s, b.kin_hw_lag_s,
                             gate=np.inf, reset_rad=np.inf, lag_rate=b.kin_lag_rate,
                             sigma_lag0=b.kin_sigma_lag0_s, max_lag_s=b.max_lag_s, sigma_age=g[:, 2])
        bank.track_loglik = True
        replay_bank(bank, rec.t, rec.q, rec.dq, b.gap_s)
        out[i] = bank.loglik
    return out


def age_sd_ml(loglik: np.ndarray, grid: Sequence[Sequence[float]] = AGE_ML_GRID,
              rows: Sequence[int] | None = None) -> tuple[float, tuple[float, ...]]:
    """Step 0 from ``age_loglik``'s table (over ``rows``, default all): (the maximum-likelihood
    age SD in s, the whole ML candidate of ``grid``)."""
    table = loglik if rows is None else loglik[list(rows)]
    if table.shape[0] == 0:
        raise ValueError("age_sd_ml: no recordings")
    total = table.sum(axis=0)
    best = tuple(float(v) for v in grid[int(np.argmax(total))])
    return best[2], best


def replay_scores(recordings: Sequence[tuple[object, np.ndarray]],
                  configs: Sequence[EstimatorConfig]) -> list[Scores]:
    """``Scores`` of each of ``configs`` (one candidate each, replayed by the estimator itself) on
    each (recording, reference velocity) pair."""
    from .estimator import VelocityEstimator
    from .evaluation import FAST_RAD_S, replay, velocity_p95

    out = []
    for rec, ref in recordings:
        pooled, fast = [], []
        for cfg in configs:
            dq = replay(VelocityEstimator(cfg), rec)[1]
            pooled.append(velocity_p95(dq, ref))
            fast.append(velocity_p95(dq, ref, fast_rad_s=FAST_RAD_S))
        out.append(Scores(rec.name, np.array(pooled), np.array(fast), velocity_p95(rec.dq, ref),
                          velocity_p95(rec.dq, ref, fast_rad_s=FAST_RAD_S)))
    return out


def kalman_acc_scores(recordings: Sequence[tuple[object, np.ndarray]],
                      base: EstimatorConfig | None = None,
                      grid: Sequence[tuple[float, float]] = KALMAN_ACC_GRID) -> list[Scores]:
    """Step 4: ``Scores`` of ``base`` (the fused estimator) with each ``grid`` acceleration noise
    on each (recording, reference velocity) pair (about 2 s per candidate and recording)."""
    b = base or EstimatorConfig()
    return replay_scores(recordings, [replace(b, sigma_acc_rad_s2=tuple(acc)) for acc in grid])


def kalman_schedule_scores(recordings: Sequence[tuple[object, np.ndarray]],
                           base: EstimatorConfig | None = None,
                           grid: Sequence[tuple[tuple[float, float], float]] = KALMAN_SCHEDULE_GRID
                           ) -> list[Scores]:
    """``Scores`` of ``base`` with ``method="kalman"`` and each ``grid`` candidate
    (sigma_acc_rad_s2, sigma_acc_fast_factor) on each (recording, reference velocity) pair."""
    b = replace(base or EstimatorConfig(), method="kalman")
    return replay_scores(recordings, [replace(b, sigma_acc_rad_s2=tuple(acc),
                                              sigma_acc_fast_factor=float(factor))
                                      for acc, factor in grid])


@dataclass(frozen=True)
class Scores:
    """p95 of one recording: per candidate (C,) pooled and fast, and the raw hardware velocity's."""

    name: str
    pooled: np.ndarray
    fast: np.ndarray
    raw_pooled: float
    raw_fast: float

    def loss(self) -> np.ndarray:
        """(C,) the loss of step 2 of the procedure."""
        out = np.log(self.pooled / self.raw_pooled)
        if math.isfinite(self.raw_fast):
            out = out + np.log(self.fast / self.raw_fast)
        return out


def choose(training: Sequence[Scores]) -> int:
    """Index of the candidate with the smallest mean loss over ``training``."""
    if not training:
        raise ValueError("choose: no training recordings")
    return int(np.argmin(np.mean([s.loss() for s in training], axis=0)))


def leave_one_out(scores: Sequence[Scores]) -> list[int]:
    """For each recording, the candidate chosen on all the others (step 3)."""
    return [choose([s for j, s in enumerate(scores) if j != i]) for i in range(len(scores))]


__all__ = ["AGE_ML_GRID", "CANDIDATE_FIELDS", "KALMAN_ACC_GRID", "KALMAN_SCHEDULE_GRID", "TUNING_GRID",
           "Scores", "age_loglik", "age_sd_ml", "candidate_config", "choose", "grid_velocities",
           "kalman_acc_scores", "kalman_schedule_scores", "leave_one_out", "replay_scores",
           "search_grid"]
