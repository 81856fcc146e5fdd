"""The acrobot's upright against damping on its passive shoulder (decision 0035): the claim that
the slow unstable mode loses its input at about 3.4 mN m s/rad, checked against an independent
continuous-time linearisation from the mass matrix and the gravity terms, and the consequences
``benchmarks/acrobot_noise_hold.py --damping-sweep`` prints."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.optimize as so

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from acrobot_noise_hold import linearisation, lqr_gain, spectral_radius, unstable_modes  # noqa: E402

import dp_model  # noqa: E402

pytestmark = pytest.mark.unit


def _continuous_slow_mode_input(params: dp_model.BaseParams, b1_extra: float) -> float:
    """|w' B| of the slower unstable mode of M ddq + D dq - G dq = [0, u] at upright (q2 = 0, so
    M is the hanging one; the gravity stiffness flips sign), w the unit left eigenvector."""
    m = params.mass_matrix(0.0)
    g = np.array([[params.P4 + params.P5, params.P5], [params.P5, params.P5]])
    d = np.diag([params.b1 + b1_extra, params.b2])
    minv = np.linalg.inv(m)
    a = np.block([[np.zeros((2, 2)), np.eye(2)], [minv @ g, -minv @ d]])
    b = np.concatenate([np.zeros(2), minv @ np.array([0.0, 1.0])])
    lam, w = np.linalg.eig(a.T)
    unstable = [i for i in np.argsort(lam.real) if lam[i].real > 0]
    slow = w[:, unstable[0]]
    return float(abs(slow @ b) / np.linalg.norm(slow))


def test_the_slow_mode_loses_its_input_where_both_linearisations_say() -> None:
    p = dp_model.load_shipped()
    cont = so.minimize_scalar(lambda b: _continuous_slow_mode_input(p, b), bounds=(0.001, 0.01),
                              method="bounded")
    disc = so.minimize_scalar(lambda b: unstable_modes(*linearisation(p, b))[-1][1],
                              bounds=(0.001, 0.01), method="bounded")
    assert cont.fun < 1e-3 * _continuous_slow_mode_input(p, 0.0)     # a true zero, not a dip
    assert disc.x == pytest.approx(cont.x, rel=0.02)
    assert 0.003 < disc.x < 0.004                                      # decision 0035's 0.00337


def test_no_static_gain_holds_the_upright_at_every_shoulder_damping() -> None:
    """The friction-free LQR is stable undamped and unstable at the Coulomb band's 0.034; at the
    uncontrollable damping every gain leaves the slow mode's growth (> 1 per period)."""
    p = dp_model.load_shipped()
    k = lqr_gain(p)
    assert spectral_radius(*linearisation(p, 0.0), k) < 1.0
    assert spectral_radius(*linearisation(p, p.cf1 / 0.05), k) > 1.5
    a, b = linearisation(p, 0.00337)
    rate = unstable_modes(a, b)[-1][0]
    rng = np.random.default_rng(0)
    for gain in [k, -k, *(k * rng.uniform(-3.0, 3.0, 4) for _ in range(50))]:
        assert spectral_radius(a, b, gain) > np.exp(rate * 0.0025) - 1e-3
