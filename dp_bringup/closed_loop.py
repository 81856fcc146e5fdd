"""Closed loop without ROS with the product's estimator: see ``dp_hardware_bridge.lockstep``."""

from __future__ import annotations

from dp_estimator import EstimatorConfig, VelocityEstimator
from dp_hardware_bridge.lockstep import ClosedLoopLog, Estimator, Stepper, run_lockstep
from dp_hardware_bridge.sim_plant import SimPlant


def run_closed_loop(plant: SimPlant, controller: Stepper, duration_s: float,
                    estimator: Estimator | None = None) -> ClosedLoopLog:
    """Run ``duration_s`` of lock-step simulation (default estimator: ``VelocityEstimator`` with
    its default config, the controller side's own model); stops early on a platform exception."""
    return run_lockstep(plant, controller, duration_s, estimator or VelocityEstimator(EstimatorConfig()))


__all__ = ["ClosedLoopLog", "run_closed_loop"]
