"""Commissioning a cell online: identify it from the controller's log, plan references (no rclpy).

``commission`` is one work item: the online identification (``dp_sysid.online.identify``) and,
if the identified model explains the data clearly better, the re-planned reference of each
gravity candidate (``dp_reference.rescale``) tracked by this package's RTI.  ``plan_alternatives``
plans the other candidates of an adopted identification later.  Both are child-process safe.

Timing (docs/decisions/0001-modelled-compute-time.md): in lock-step simulation a result is adopted
once the simulated time has advanced by the work's *modelled* compute time
(``compute_time_s``: one figure per work item, stored in ``AdaptationConfig``), never by a
clock reading, so a seed gives the same trial on any machine and load; the measured CPU time is
recorded beside it.  In real time (``executor: process``) the child process takes what it takes.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from dp_model import BaseParams
from dp_model.robots import MAIN_TORQUE_LIMIT_NM, PLATFORM_TORQUE_LIMIT_NM
from dp_model.settings import check_settings, from_mapping, setting
from dp_reference.rescale import GRAVITY_TERMS, INERTIA_TERMS, Replan, similarity_scales

from .config import NmpcConfig, check_fields


@dataclass(frozen=True)
class AdaptationConfig:
    """When and how the controller identifies its cell and re-plans (SI units: s, rad/s).

    ``enabled`` has no default of its own here: the robot file's ``adaptation:`` section and the
    caller (``factory.build_controller``) decide; False only for a config built in code.
    """

    enabled: bool = setting(False, "identify and re-plan online (set where the controller is built)")
    executor: str = setting("inline", "inline (lock-step simulation) or process (real time)",
                            choices=("inline", "process"))
    min_data_s: float = setting(4.0, "logged moving data needed before identifying", unit="s", min=0.0)
    max_data_s: float = setting(30.0, "the most recent data used", unit="s", min=0.0)
    window_s: float = setting(0.4, "re-anchored window length (the spec's 80 steps at 5 ms)", unit="s",
                              min=0.0)
    moving_rad_s: float = setting(0.5, "a window counts only if some |dq| exceeds this", unit="rad/s",
                                  min=0.0)
    latency_steps: tuple[int, ...] = setting(
        (1, 2, 3), "command delays tried, in updates; not 0: a command computed from sample k acts "
        "from k + 1 at the earliest", min=0)
    outlier_factor: float = setting(6.0, "windows with MSE above this x the median are dropped", min=0.0)
    min_improvement: float = setting(0.5, "adopt only if cost(identified) < this x cost(current) ...",
                                     min=0.0)
    min_param_change: float = setting(0.03, "... and an inertia or gravity term moved by this fraction",
                                      min=0.0)
    max_adaptations: int = setting(4, "identifications adopted per run", min=0)
    max_identifications: int = setting(8, "identifications per run, adopted or not (each costs seconds "
                                       "of work)", min=0)
    gravity_factors: tuple[float, ...] = setting(
        (1.0, 1.03, 0.97), "candidates per adopted identification: P4, P5 x factor, each in (0.5, 2)",
        min=0.5, min_exclusive=True)
    switch_after_failures: int = setting(2, "lost swing-ups in a row before another candidate is tried",
                                         min=1)
    min_gap_s: float = setting(10.0, "simulated/real time between two identifications", unit="s", min=0.0)
    fit_max_iter: int = setting(30, "IPOPT iterations per fit, no trf fallback", min=0)
    max_windows: int = setting(24, "windows per fit, spread evenly over the log", min=3)
    free_anchors: bool = setting(True, "estimate each window's initial state (noisy logged states)")
    free_anchor_delays: int = setting(2, "delays (best by the anchored fit) refitted with free anchors",
                                      min=1)
    fit_max_substep_s: float = setting(0.00084, "RK4 substep of the fit: stable on the stiff friction "
                                       "at rest", unit="s", min=0.0)
    max_torque_nm: float = setting(MAIN_TORQUE_LIMIT_NM, "cap of the widened NMPC torque bound (the "
                                   "supervisor's 0.13 N m: the graph clips there too)", unit="N m",
                                   min=0.0, max=PLATFORM_TORQUE_LIMIT_NM)
    compensate_latency: bool = setting(True, "the adopted NMPC compensates the identified loop delay")
    replan: str = setting("simulation", "simulation (rescale.replan_by_simulation) or ocp (seeded OCP)",
                          choices=("simulation", "ocp"))
    ocp_max_iter: int = setting(200, "IPOPT iterations of the seeded swing-up OCP", min=0)
    identification_compute_s: float = setting(3.5, "modelled compute time of one identification "
                                              "(docs/decisions/0001-modelled-compute-time.md)",
                                              unit="s", min=0.0)
    plan_compute_s: float = setting(1.1, "modelled compute time of one candidate's re-planned reference",
                                    unit="s", min=0.0)

    def __post_init__(self) -> None:
        check_settings(self)
        for f in fields(self):          # the schema checks ranges; a number must also be finite
            v = getattr(self, f.name)
            if f.type in ("int", "float") and not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"AdaptationConfig.{f.name} must be a finite number >= 0, got {v!r}")
        if not self.latency_steps or any(int(k) < 0 for k in self.latency_steps):
            raise ValueError("AdaptationConfig.latency_steps must be a non-empty list of delays >= 0")
        if not self.gravity_factors or not all(0.5 < float(k) < 2.0 for k in self.gravity_factors):
            raise ValueError("AdaptationConfig.gravity_factors must be a non-empty list of factors "
                             f"in (0.5, 2), got {self.gravity_factors!r}")

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> AdaptationConfig:
        check_fields(cls, values, "AdaptationConfig: unknown field(s)")
        return from_mapping(cls, values)

    def compute_time_s(self, identifications: int, plans: int) -> float:
        """Modelled compute time of a work item with that many identifications and plans, s."""
        return identifications * self.identification_compute_s + plans * self.plan_compute_s


def load_adaptation_config(robot: str, path: str | None = None, **overrides: Any) -> AdaptationConfig:
    """The ``adaptation:`` section of ``dp_nmpc/config/{robot}.yaml`` (or ``path``), then overrides."""
    from .config import load_section

    return load_section(robot, "adaptation", AdaptationConfig.from_dict, path, **overrides)


# ---------------------------------------------------------------------- results


@dataclass(frozen=True)
class PlannedCandidate:
    """A model (the identified one, gravity terms x ``gravity_factor``) and its reference."""

    params: dict[str, float]
    gravity_factor: float
    X: np.ndarray
    U: np.ndarray
    replan: Replan


@dataclass(frozen=True)
class Commissioning:
    """Result of ``commission``: ``record`` is its JSON account (``adaptations`` entry);
    ``candidates`` the planned ones (first = factor 1, adopted at once), ``pending_factors`` the
    gravity factors still to plan (``plan_alternatives``)."""

    record: dict[str, Any]
    adopt: bool = False
    params: dict[str, float] | None = None
    latency_steps: int = 0
    nmpc_overrides: dict[str, float] = dataclasses.field(default_factory=dict)
    candidates: tuple[PlannedCandidate, ...] = ()
    pending_factors: tuple[float, ...] = ()
    compute_s: float = 0.0           # modelled (see the module docstring)


@dataclass(frozen=True)
class Alternatives:
    """Result of ``plan_alternatives``."""

    candidates: tuple[PlannedCandidate, ...]
    cpu_s: float
    compute_s: float
    error: str | None = None


# ---------------------------------------------------------------------- work items


def adopted_nmpc_overrides(latency_steps: int, params: BaseParams, reference_params: BaseParams,
                           nmpc_config: NmpcConfig, config: AdaptationConfig) -> dict[str, float]:
    """NMPC settings for the identified cell: the loop delay compensated, and the torque and
    velocity bounds widened by the similarity scales, the torque capped at ``max_torque_nm``."""
    out: dict[str, float] = {}
    period = nmpc_config.control_period_s
    if config.compensate_latency:
        out["latency_compensation_s"] = max(latency_steps, 1) * period
    sigma, g = similarity_scales(params, reference_params)
    out["main_torque_limit_nm"] = min(nmpc_config.main_torque_limit_nm * max(g, 1.0), config.max_torque_nm)
    out["velocity_max_rad_s"] = nmpc_config.velocity_max_rad_s * max(1.0 / sigma, 1.0)
    return out


def _make_rti(params: BaseParams, dt: float, config: NmpcConfig, X: np.ndarray, U: np.ndarray) -> Any:
    from .rti import RtiController

    return RtiController(params, X, U, dt, config)


def _plan_candidate(params: BaseParams, k: float, latency_steps: int, robot: str, mode: str,
                    X: np.ndarray, U: np.ndarray, swing_up_nodes: int, dt: float,
                    reference_params: BaseParams, nmpc_config: NmpcConfig, config: AdaptationConfig
                    ) -> PlannedCandidate:
    """The model with its gravity terms x ``k``, and its re-planned reference."""
    from dp_reference.rescale import replan, replan_by_simulation

    pk = params if k == 1.0 else params.scaled(P4=k, P5=k)
    if config.replan == "simulation":
        r = replan_by_simulation(pk, robot, latency_steps, X, U, swing_up_nodes, dt, reference_params,
                                 functools.partial(_make_rti, pk, dt, nmpc_config),
                                 nmpc_config.control_period_s, float(np.max(nmpc_config.torque_upper())),
                                 nmpc_config.assist_limit_nm if mode == "assisted" else 0.0)
    else:
        r = replan(pk, robot, mode, X, U, swing_up_nodes, dt, reference_params, config.ocp_max_iter)
    return PlannedCandidate(pk.values(), float(k), r.X, r.U, r)


def commission(t: np.ndarray, x: np.ndarray, u: np.ndarray, current: BaseParams, robot: str,
               mode: str, X: np.ndarray, U: np.ndarray, swing_up_nodes: int, dt: float,
               reference_params: BaseParams, config: AdaptationConfig, nmpc_config: NmpcConfig,
               failing: bool = False, alternatives: bool = True) -> Commissioning:
    """Identify, and re-plan if the identified model is clearly better (child-process safe).

    ``failing``: the current swing-ups keep failing; then any identified model that explains the
    data better than the current one is adopted, without the ``min_improvement`` and
    ``min_param_change`` margins.  ``alternatives`` false: only the first gravity factor is
    planned (the others later, by ``plan_alternatives``).
    """
    from dp_sysid.online import identify

    t_start, cpu_start = time.perf_counter(), time.process_time()
    ident = identify(t, x, u, current, config)
    rec: dict[str, Any] = {"identified": ident is not None}
    out: dict[str, Any] = {}
    planned: tuple[float, ...] = ()
    if ident is None:
        rec["reason"] = "too few moving windows"
    else:
        rec.update({"latency_steps": ident.latency_steps, "cost": ident.cost,
                    "cost_current": ident.cost_current, "windows": ident.windows,
                    "dropped": ident.dropped, "fit_time_s": ident.fit_time_s,
                    "params": ident.params.values()})
        v, v0 = ident.params.values(), current.values()
        change = max(abs(v[n] / v0[n] - 1.0) for n in (*INERTIA_TERMS, *GRAVITY_TERMS))
        rec["max_inertia_gravity_change"] = change
        better = ((ident.cost < config.min_improvement * ident.cost_current
                   and change >= config.min_param_change)
                  or (failing and ident.cost < ident.cost_current))
        rec["adopt"] = bool(better)
        rec["failing"] = bool(failing)
        if not better:
            rec["reason"] = (f"identified model not clearly different: cost {ident.cost:.4g} vs "
                             f"{ident.cost_current:.4g} (adopt below {config.min_improvement:g} x), largest "
                             f"inertia/gravity change {change:.1%} (adopt from "
                             f"{config.min_param_change:.0%})")
        else:
            overrides = adopted_nmpc_overrides(ident.latency_steps, ident.params, reference_params,
                                               nmpc_config, config)
            cfg = dataclasses.replace(nmpc_config, **overrides)
            factors = tuple(config.gravity_factors)
            planned = factors if alternatives else factors[:1]
            cands = tuple(_plan_candidate(ident.params, k, ident.latency_steps, robot, mode, X, U,
                                          swing_up_nodes, dt, reference_params, cfg, config)
                          for k in planned)
            rp = cands[0].replan
            rec.update({"nmpc_overrides": overrides, "replan": config.replan,
                        "replan_converged": rp.converged, "replan_status": rp.status,
                        "sigma": rp.sigma, "torque_scale": rp.torque_scale,
                        "swing_up_s": rp.duration_s, "replan_time_s": rp.solve_time_s})
            out = {"adopt": True, "params": ident.params.values(), "latency_steps": ident.latency_steps,
                   "nmpc_overrides": overrides, "candidates": cands,
                   "pending_factors": factors[len(planned):]}
    compute = config.compute_time_s(1, len(planned))
    rec.update({"wall_s": time.perf_counter() - t_start, "cpu_s": time.process_time() - cpu_start,
                "compute_s": compute})
    return Commissioning(record=rec, compute_s=compute, **out)


def plan_alternatives(params: dict[str, float], factors: tuple[float, ...], latency_steps: int,
                      robot: str, mode: str, X: np.ndarray, U: np.ndarray, swing_up_nodes: int,
                      dt: float, reference_params: BaseParams, nmpc_config: NmpcConfig,
                      config: AdaptationConfig) -> Alternatives:
    """The references of the other gravity factors of an adopted identification (``nmpc_config``
    with its overrides); child-process safe."""
    cpu_start = time.process_time()
    p = BaseParams(**params)
    cands = tuple(_plan_candidate(p, k, latency_steps, robot, mode, X, U, swing_up_nodes, dt,
                                  reference_params, nmpc_config, config) for k in factors)
    return Alternatives(cands, time.process_time() - cpu_start, config.compute_time_s(0, len(factors)))


def warm_up() -> bool:
    """Build the identification's compiled functions in this process (child-process safe)."""
    from dp_sysid.objective import build_step_functions

    return build_step_functions()


def normal_priority() -> None:
    """The calling thread back to SCHED_OTHER at nice >= 0 (a worker thread or process started
    from a real-time thread inherits its policy: a fit at SCHED_FIFO starves the loop beside
    it); never raises."""
    import os
    import threading

    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        tid = threading.get_native_id()
        if os.getpriority(os.PRIO_PROCESS, tid) < 0:
            os.setpriority(os.PRIO_PROCESS, tid, 0)
    except (AttributeError, OSError):
        pass


def identification_pool() -> ProcessPoolExecutor:
    """One spawned worker process for the work items (real time), at normal priority."""
    import multiprocessing as mp

    return ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"), initializer=normal_priority)


__all__ = ["AdaptationConfig", "Alternatives", "Commissioning", "PlannedCandidate",
           "adopted_nmpc_overrides", "commission", "identification_pool", "load_adaptation_config",
           "normal_priority",
           "plan_alternatives", "warm_up"]
