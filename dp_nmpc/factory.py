"""The one place controllers are assembled (no rclpy): RTI, optionally wrapped in recovery, and
that optionally in online adaptation.  The node, the lock-step loop, the benchmarks and the
bring-up all call ``build_controller``."""

from __future__ import annotations

from typing import Any

import numpy as np

from dp_model import BaseParams

from .commissioning import AdaptationConfig, load_adaptation_config
from .config import NmpcConfig, load_config
from .interface import Controller
from .recovery import RecoveringController, RecoveryConfig, load_recovery_config
from .rti import RtiController


def build_controller(robot: str, mode: str = "compliant", params: BaseParams | None = None, *,
                     reference: tuple[np.ndarray, np.ndarray, float] | None = None,
                     nmpc: NmpcConfig | dict[str, Any] | None = None,
                     recovery: bool | RecoveryConfig | dict[str, Any] = True,
                     adaptation: bool | AdaptationConfig | dict[str, Any] = False,
                     swing_up_nodes: int | None = None) -> Controller:
    """A controller for ``robot`` / ``mode`` with model ``params`` (default: the shipped one).

    reference : (X (4, n), U (2, n-1), dt s) or None for the shipped reference of ``params``
    nmpc : an ``NmpcConfig``, or overrides of the robot file's
    recovery : False (bare RTI), True (the robot file's ``recovery:``), a config or overrides
    adaptation : False, True (the robot file's ``adaptation:`` section), a config or overrides
        (a dict enables it unless it says ``enabled: false``); needs recovery
    """
    import dp_model

    params = params or dp_model.load_shipped()
    if reference is None:
        from dp_reference.reference_file import load_shipped_reference

        ref = load_shipped_reference(robot, mode, params=params)
        reference = (ref.X, ref.U, ref.dt)
        swing_up_nodes = ref.swing_up_nodes if swing_up_nodes is None else swing_up_nodes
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


def _adaptation_config(robot: str, adaptation: bool | AdaptationConfig | dict[str, Any]) -> AdaptationConfig:
    if isinstance(adaptation, AdaptationConfig):
        return adaptation
    if isinstance(adaptation, bool):
        return load_adaptation_config(robot, enabled=adaptation)
    return load_adaptation_config(robot, **{"enabled": True, **adaptation})


__all__ = ["build_controller"]
