"""The one place controllers are assembled (no rclpy): RTI, optionally wrapped in recovery, that
optionally in online adaptation, and the whole optionally in an identification before the first
swing-up (``startup``).  The node, the lock-step loop, the benchmarks and the bring-up all call
``build_controller``."""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from dp_model import BaseParams
from dp_model.robots import get_robot

from .commissioning import AdaptationConfig, load_adaptation_config
from .config import NmpcConfig, load_config
from .interface import Controller
from .recovery import RecoveringController, RecoveryConfig, brake_command, load_recovery_config
from .rti import RtiController
from .startup import StartupConfig, StartupController, load_startup_config


def build_controller(robot: str, mode: str = "compliant", params: BaseParams | None = None, *,
                     reference: tuple[np.ndarray, np.ndarray, float] | None = None,
                     nmpc: NmpcConfig | dict[str, Any] | None = None,
                     recovery: bool | RecoveryConfig | dict[str, Any] = True,
                     adaptation: bool | AdaptationConfig | dict[str, Any] = False,
                     startup: bool | StartupConfig | dict[str, Any] | None = None,
                     swing_up_nodes: int | None = None) -> Controller:
    """A controller for ``robot`` / ``mode`` with model ``params`` (default: the shipped one).

    reference : (X (4, n), U (2, n-1), dt s) or None for the shipped reference of ``params``
    nmpc : an ``NmpcConfig``, or overrides of the robot file's
    recovery : False (bare RTI), True (the robot file's ``recovery:``), a config or overrides
    adaptation : False, True (the robot file's ``adaptation:`` section), a config or overrides
        (a dict enables it unless it says ``enabled: false``); needs recovery
    startup : None (the robot file's ``startup:`` section decides; off for a bare RTI), False,
        True, a config or overrides (a dict enables it unless it says ``enabled: false``); needs
        recovery.  The
        controller identifies the cell first, then this factory builds the rest for the
        identified model with ``reference`` re-scaled to it (``dp_nmpc.startup``)
    """
    import dp_model

    params = params or dp_model.load_shipped()
    if reference is None:
        reference, swing_up_nodes = _shipped_reference(robot, mode, params, swing_up_nodes)
    st = _startup_config(robot, startup)
    if st.enabled and recovery is False:
        if startup is not None and startup is not False:
            raise ValueError("startup identification needs recovery (it hands over to a braking controller)")
    elif st.enabled:
        return _startup(robot, mode, params, reference, nmpc, recovery, adaptation, st, swing_up_nodes)
    cfg = nmpc if isinstance(nmpc, NmpcConfig) else load_config(robot, mode, **(nmpc or {}))
    X, U, dt = reference
    rti = RtiController(params, X, U, dt, cfg)
    ad = _adaptation_config(robot, adaptation)
    if recovery is False:
        if ad.enabled:
            raise ValueError("adaptation needs recovery (it adopts a new model only while braking)")
        return rti
    rec = (recovery if isinstance(recovery, RecoveryConfig)
           else load_recovery_config(robot, **({} if recovery is True else recovery)))
    ctrl = RecoveringController(rti, robot, rec)
    if not ad.enabled:
        return ctrl
    from .adaptive import AdaptiveController

    return AdaptiveController(ctrl, ad, swing_up_nodes=swing_up_nodes)


def _shipped_reference(robot: str, mode: str, params: BaseParams, swing_up_nodes: int | None
                       ) -> tuple[tuple[np.ndarray, np.ndarray, float], int]:
    from dp_reference.reference_file import load_shipped_reference

    ref = load_shipped_reference(robot, mode, params=params)
    return (ref.X, ref.U, ref.dt), ref.swing_up_nodes if swing_up_nodes is None else swing_up_nodes


def _startup(robot: str, mode: str, params: BaseParams,
             reference: tuple[np.ndarray, np.ndarray, float],
             nmpc: NmpcConfig | dict[str, Any] | None, recovery: bool | RecoveryConfig | dict[str, Any],
             adaptation: bool | AdaptationConfig | dict[str, Any], st: StartupConfig,
             swing_up_nodes: int | None) -> Controller:
    X, U, dt = reference
    nodes = int(swing_up_nodes if swing_up_nodes is not None else U.shape[1])
    base_cfg = nmpc if isinstance(nmpc, NmpcConfig) else load_config(robot, mode, **(nmpc or {}))
    bound = float(np.max(base_cfg.torque_upper()))

    rec = (recovery if isinstance(recovery, RecoveryConfig)
           else load_recovery_config(robot, **({} if recovery is True else recovery)))

    def make(identified: BaseParams, overrides: dict[str, float]) -> Controller:
        import dataclasses

        limit = float(overrides.get("main_torque_limit_nm", bound))     # noise headroom (0039)
        Xh, Uh, n_up = rescaled_reference(reference, nodes, params, identified, min(bound, limit))
        brake_cfg = (dataclasses.replace(rec, torque_limit_nm=min(rec.torque_limit_nm, limit))
                     if limit < bound else rec)
        return build_controller(robot, mode, identified, reference=(Xh, Uh, dt),
                                nmpc=dataclasses.replace(base_cfg, **overrides), recovery=brake_cfg,
                                adaptation=adaptation, startup=False, swing_up_nodes=n_up)

    brake = functools.partial(brake_command, rec, get_robot(robot))     # no RTI built for braking
    if st.executor in ("thread", "process"):
        # Real time: the NMPC's compiled functions loaded now, before the booking, so that the
        # rebuild after the fit (in a thread beside the loop) finds them (decision 0060).
        RtiController(params, X, U, dt, base_cfg).close()
    return StartupController(make, params, robot, st, brake, base_cfg.control_period_s)


def rescaled_reference(reference: tuple[np.ndarray, np.ndarray, float], swing_up_nodes: int,
                       prior: BaseParams, params: BaseParams, torque_bound_nm: float
                       ) -> tuple[np.ndarray, np.ndarray, int]:
    """``reference`` (planned for ``prior``) re-timed and re-scaled to ``params`` by the similarity
    transform, its torque clipped to the bound, the upright hold appended as long as before:
    (X, U, swing-up nodes).  What the startup identification adopts (decision 0022)."""
    from dp_reference.generate import append_hold
    from dp_reference.rescale import scaled_reference, similarity_scales

    X, U, dt = reference
    sigma, g = similarity_scales(params, prior)
    Xs, Us = scaled_reference(X, U, swing_up_nodes, dt, sigma, g)
    Xh, Uh = append_hold(Xs, np.clip(Us, -torque_bound_nm, torque_bound_nm),
                         (X.shape[1] - 1 - swing_up_nodes) * dt, dt)
    return Xh, Uh, Us.shape[1]


def _startup_config(robot: str, startup: bool | StartupConfig | dict[str, Any] | None) -> StartupConfig:
    if isinstance(startup, StartupConfig):
        return startup
    if startup is None:
        return load_startup_config(robot)
    if isinstance(startup, bool):
        return load_startup_config(robot, enabled=startup)
    return load_startup_config(robot, **{"enabled": True, **startup})


def _adaptation_config(robot: str, adaptation: bool | AdaptationConfig | dict[str, Any]) -> AdaptationConfig:
    if isinstance(adaptation, AdaptationConfig):
        return adaptation
    if isinstance(adaptation, bool):
        return load_adaptation_config(robot, enabled=adaptation)
    return load_adaptation_config(robot, **{"enabled": True, **adaptation})


__all__ = ["build_controller", "rescaled_reference"]
