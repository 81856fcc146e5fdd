"""Unwrapping and velocity estimation for the CloudPendulum state (library; node in ``node``)."""

from .estimator import METHODS, EstimatorConfig, VelocityEstimator

__all__ = ["METHODS", "EstimatorConfig", "VelocityEstimator"]
