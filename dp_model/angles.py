"""The one angle wrap of the project, for NumPy values and CasADi expressions (no ROS)."""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np

_CASADI_TYPES = (ca.SX, ca.MX, ca.DM)
_TWO_PI = 2 * math.pi


def wrap_angle(a: Any) -> Any:
    """Angle(s) ``a`` [rad] wrapped to one turn around 0.

    NumPy arrays, NumPy / Python scalars -> ``(a + pi) mod 2 pi - pi`` (NumPy array or scalar,
    float), range [-pi, pi): exactly +-pi both give -pi (rounding can still give +pi for an input
    within an ulp below an odd multiple of pi, e.g. ``nextafter(-pi, -inf)``).

    CasADi ``SX`` / ``MX`` / ``DM`` -> ``atan2(sin a, cos a)`` (same type), range [-pi, pi]:
    smooth with derivative 1 everywhere, which the NLPs (dp_sysid residuals, NMPC stage cost)
    need; at exactly +-pi (and other odd multiples of pi) the result is +pi or -pi following the
    sign of the rounded ``sin a`` (``pi`` -> ``pi``, ``-pi`` -> ``-pi``).  Elsewhere both branches
    agree to rounding (tests/test_wrap_angle.py), and ``|wrap_angle(a)|`` agrees everywhere.
    """
    if isinstance(a, _CASADI_TYPES):
        return ca.atan2(ca.sin(a), ca.cos(a))
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


def wrap_float(a: float) -> float:
    """``wrap_angle`` of one Python float, as a float: the same bits (Python's float ``%`` is
    NumPy's ``remainder``), without NumPy's per-call cost in the control loop."""
    return (a + math.pi) % _TWO_PI - math.pi


__all__ = ["wrap_angle", "wrap_float"]
