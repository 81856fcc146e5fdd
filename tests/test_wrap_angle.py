"""dp_model.wrap_angle: one wrap for NumPy values and CasADi expressions, agreeing on a grid
that includes the +-pi boundaries; the convention at exactly +-pi is the documented one."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from dp_model import wrap_angle, wrap_float

pytestmark = pytest.mark.unit

PI = math.pi
GRID = np.concatenate([np.linspace(-7 * PI, 7 * PI, 2001), [-PI, PI, -3 * PI, 3 * PI, 0.0, 1e-12, -1e-12],
                       np.nextafter(PI, [0.0, 10.0]), np.nextafter(-PI, [0.0, -10.0]), [50.0, -123.4]])


def _casadi_values(a: np.ndarray, sym: type) -> np.ndarray:
    x = sym.sym("x")
    f = ca.Function("w", [x], [wrap_angle(x)])
    return np.array([float(f(v)) for v in a])


def test_numpy_range_and_values():
    w = wrap_angle(GRID)
    assert np.all((w >= -PI) & (w <= PI))
    # [-pi, pi) but for rounding: an input one ulp below -pi gives +pi
    assert np.all(w[np.abs(np.abs(w) - PI) > 1e-15] < PI)
    assert wrap_angle(np.nextafter(-PI, -10.0)) == PI
    # an independent computation: the remainder towards the nearest multiple of 2 pi
    k = np.round(GRID / (2 * PI))
    ref = GRID - 2 * PI * k
    ok = np.abs(np.abs(ref) - PI) > 1e-9
    np.testing.assert_allclose(w[ok], ref[ok], atol=1e-12)
    # convention: exactly +-pi (and odd multiples) -> -pi
    assert wrap_angle(PI) == -PI and wrap_angle(-PI) == -PI
    np.testing.assert_allclose(wrap_angle(np.array([3 * PI, -3 * PI])), [-PI, -PI], atol=1e-12)
    assert isinstance(wrap_angle(1.0), float) and wrap_angle(np.zeros((3, 2))).shape == (3, 2)


@pytest.mark.parametrize("sym", [ca.SX, ca.MX])
def test_casadi_agrees_with_numpy(sym):
    wn = wrap_angle(GRID)
    wc = _casadi_values(GRID, sym)
    assert np.all((wc >= -PI) & (wc <= PI))
    boundary = np.abs(np.abs(wn) - PI) < 1e-9
    assert boundary.sum() >= 6                       # the grid does include the boundaries
    np.testing.assert_allclose(wc[~boundary], wn[~boundary], atol=1e-12)
    # at the boundary both are one turn from each other, and |wrap| agrees everywhere
    np.testing.assert_allclose(np.abs(wc), np.abs(wn), atol=1e-12)
    np.testing.assert_allclose(np.cos(wc), np.cos(wn), atol=1e-12)
    # symbolic convention: the sign of the rounded sin (pi -> pi, -pi -> -pi)
    assert _casadi_values(np.array([PI]), sym)[0] == pytest.approx(PI, abs=1e-15)
    assert _casadi_values(np.array([-PI]), sym)[0] == pytest.approx(-PI, abs=1e-15)


def test_casadi_types_and_derivative():
    assert isinstance(wrap_angle(ca.SX.sym("a")), ca.SX)
    assert isinstance(wrap_angle(ca.MX.sym("a")), ca.MX)
    dm = wrap_angle(ca.DM([0.5, 4.0]))
    assert isinstance(dm, ca.DM)
    np.testing.assert_allclose(np.array(dm).ravel(), wrap_angle(np.array([0.5, 4.0])), atol=1e-15)
    x = ca.SX.sym("x")
    d = ca.Function("d", [x], [ca.jacobian(wrap_angle(x), x)])
    assert np.allclose([float(d(v)) for v in GRID], 1.0)          # smooth for the NLPs
    vec = ca.SX.sym("v", 3)
    assert wrap_angle(vec).shape == (3, 1)


def test_float_wrap_gives_the_numpy_wraps_bits():
    """``wrap_float`` (the control loop's scalar wrap) equals ``wrap_angle`` bit for bit on the
    whole grid, the +-pi boundaries and their neighbours included."""
    for a in GRID:
        w = wrap_float(float(a))
        assert type(w) is float and w == float(wrap_angle(a)), a
