"""dp_model dynamics against an independent NumPy evaluation of the spec's equations."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

import dp_model
from dp_model import BaseParams

pytestmark = pytest.mark.unit

EPS = 0.05   # rad/s, spec
V0 = 0.5     # rad/s, spec


# ---------------------------------------------------------------- the spec, written out again


def spec_terms(x: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """M (n, 2, 2), h (n, 2), G (n, 2), tau_f (n, 2) of the spec for states x (n, 4)."""
    q1, q2, dq1, dq2 = x.T
    P1, P2, P3, P4, P5, P6, b1, b2, cf1, cf2, d1, d2 = P
    c2, s2 = np.cos(q2), np.sin(q2)
    M = np.empty((x.shape[0], 2, 2))
    M[:, 0, 0] = P1 + 2 * P2 * c2
    M[:, 0, 1] = M[:, 1, 0] = P3 + P2 * c2
    M[:, 1, 1] = P6
    h = np.stack([-P2 * s2 * (2 * dq1 * dq2 + dq2**2), P2 * s2 * dq1**2], axis=1)
    G = np.stack([P4 * np.sin(q1) + P5 * np.sin(q1 + q2), P5 * np.sin(q1 + q2)], axis=1)

    def fric(dq, b, cf, d):
        return b * dq + cf * np.tanh(dq / EPS) + d * dq * np.sqrt(dq**2 + V0**2)

    f = np.stack([fric(dq1, b1, cf1, d1), fric(dq2, b2, cf2, d2)], axis=1)
    return M, h, G, f


def spec_xdot(x: np.ndarray, tau: np.ndarray, P: np.ndarray) -> np.ndarray:
    """M ddq + h + G + tau_f = tau solved with numpy.linalg; x (n, 4), tau (n, 2) -> (n, 4)."""
    M, h, G, f = spec_terms(x, P)
    ddq = np.linalg.solve(M, (tau - h - G - f)[..., None])[..., 0]
    return np.concatenate([x[:, 2:4], ddq], axis=1)


def spec_energy(x: np.ndarray, P: np.ndarray) -> np.ndarray:
    """E = 1/2 dq' M dq + V with V = -P4 cos q1 - P5 cos(q1 + q2), so that dV/dq = G. (n,) J."""
    M, _, _, _ = spec_terms(x, P)
    dq = x[:, 2:4]
    kin = 0.5 * np.einsum("ni,nij,nj->n", dq, M, dq)
    return kin - P[3] * np.cos(x[:, 0]) - P[4] * np.cos(x[:, 0] + x[:, 1])


def random_params(rng: np.random.Generator) -> BaseParams:
    """Random valid parameters around cell 203 (rejection-sampled through BaseParams)."""
    base = dp_model.load_shipped().to_vector()
    while True:
        v = base * rng.uniform(0.3, 3.0, size=base.size)
        v[10] = rng.uniform(0.0, 1e-5)            # d1 is 0 in cell 203
        try:
            return BaseParams.from_vector(v)
        except dp_model.ParamsError:
            continue


def random_states(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    x = np.empty((n, 4))
    x[:, 0:2] = rng.uniform(-2 * np.pi, 2 * np.pi, size=(n, 2))
    x[:, 2:4] = rng.uniform(-25, 25, size=(n, 2))
    slow = rng.random(n) < 0.3                     # inside the tanh smoothing band too
    x[slow, 2:4] = rng.normal(0, 0.1, size=(int(slow.sum()), 2))
    tau = rng.uniform(-0.15, 0.15, size=(n, 2))
    return x, tau


def rel_err(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-row ||a - b|| / ||b||."""
    return np.linalg.norm(a - b, axis=-1) / np.linalg.norm(b, axis=-1)


# ---------------------------------------------------------------- tests


def test_xdot_matches_spec_cell203():
    rng = np.random.default_rng(1)
    p = dp_model.load_shipped()
    x, tau = random_states(rng, 1000)
    got = dp_model.xdot(x, tau, p)
    assert got.shape == (1000, 4)
    assert rel_err(got, spec_xdot(x, tau, p.to_vector())).max() < 1e-10


def test_xdot_matches_spec_random_params():
    rng = np.random.default_rng(2)
    worst = 0.0
    for _ in range(50):
        p = random_params(rng)
        x, tau = random_states(rng, 20)
        worst = max(worst, rel_err(dp_model.xdot(x, tau, p), spec_xdot(x, tau, p.to_vector())).max())
    assert worst < 1e-10


def test_power_balance():
    """dE/dt = dq'(tau - tau_f): the model's h is the Coriolis term of its own M."""
    rng = np.random.default_rng(3)
    p = random_params(rng)
    P = p.to_vector()
    x, tau = random_states(rng, 200)
    xd = dp_model.xdot(x, tau, p)
    M, _, G, f = spec_terms(x, P)
    dq, ddq = x[:, 2:4], xd[:, 2:4]
    s2 = np.sin(x[:, 1])
    dM = np.zeros_like(M)                          # dM/dq2
    dM[:, 0, 0] = -2 * P[1] * s2
    dM[:, 0, 1] = dM[:, 1, 0] = -P[1] * s2
    dEdt = (np.einsum("ni,ni->n", G, dq) + 0.5 * np.einsum("ni,nij,nj->n", dq, dM, dq) * dq[:, 1]
            + np.einsum("ni,nij,nj->n", dq, M, ddq))
    power = np.einsum("ni,ni->n", dq, tau - f)
    scale = np.abs(np.einsum("ni,ni->n", G, dq)) + np.abs(power) + 1e-12
    assert np.max(np.abs(dEdt - power) / scale) < 1e-9


def test_energy_matches_independent_formula():
    rng = np.random.default_rng(4)
    p = random_params(rng)
    x, _ = random_states(rng, 100)
    np.testing.assert_allclose(dp_model.energy(x, p), spec_energy(x, p.to_vector()), rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("x0", [[2.0, -1.0, 2.0, -3.0], [3.0, 0.5, 0.0, 10.0]])
def test_rk4_conserves_energy_without_friction(x0):
    p = dp_model.load_shipped()
    p = BaseParams(**{**p.values(), "b1": 0.0, "b2": 0.0, "cf1": 0.0, "cf2": 0.0, "d1": 0.0, "d2": 0.0})
    n = 5000                                       # 5 s at 1 ms
    X = dp_model.rollout(x0, np.zeros((n, 2)), 1e-3, p)
    E = spec_energy(X, p.to_vector())
    assert np.abs(X[:, 2:4]).max() > 5            # it really moves
    assert np.max(np.abs(E - E[0])) / abs(E[0]) < 1e-6


def test_friction_dissipates():
    p = dp_model.load_shipped()
    X = dp_model.rollout([2.0, -1.0, 0.0, 0.0], np.zeros((2000, 2)), 2e-3, p)
    E = spec_energy(X, p.to_vector())
    assert E[-1] < E[0] - 1e-3
    assert np.all(np.diff(E) < 1e-9)


def test_symbolic_calls_return_casadi():
    p = dp_model.load_shipped()
    x, u, dt = ca.SX.sym("x", 4), ca.SX.sym("u", 2), ca.SX.sym("dt")
    assert isinstance(dp_model.xdot(x, u, p), ca.SX)
    assert isinstance(dp_model.rk4_step(x, u, dt, p), ca.SX)
    assert isinstance(dp_model.xdot(x, u, ca.SX.sym("p", 12)), ca.SX)
    xm = ca.MX.sym("x", 4)
    assert isinstance(dp_model.rk4_step(xm, np.zeros(2), 0.01, p), ca.MX)
    # the symbolic expression evaluates to the numeric call
    f = ca.Function("f", [x, u], [dp_model.xdot(x, u, p)])
    x0, u0 = np.array([0.3, -0.2, 1.0, 2.0]), np.array([0.0, 0.05])
    np.testing.assert_allclose(np.asarray(f(x0, u0)).ravel(), dp_model.xdot(x0, u0, p), rtol=1e-14)


def test_numeric_calls_return_numpy_and_batch_matches_single():
    rng = np.random.default_rng(5)
    p = dp_model.load_shipped()
    x, tau = random_states(rng, 30)
    dts = rng.uniform(1e-3, 5e-3, size=30)
    xd = dp_model.xdot(x, tau, p)
    xn = dp_model.rk4_step(x, tau, dts, p)
    xn_common = dp_model.rk4_step(x, tau[0], 2e-3, p)
    E = dp_model.energy(x, p)
    assert isinstance(xd, np.ndarray) and isinstance(xn, np.ndarray)
    assert xd.shape == xn.shape == (30, 4) and E.shape == (30,)
    for i in range(30):
        np.testing.assert_array_equal(dp_model.xdot(x[i], tau[i], p), xd[i])
        np.testing.assert_array_equal(dp_model.rk4_step(x[i], tau[i], dts[i], p), xn[i])
        np.testing.assert_array_equal(dp_model.rk4_step(x[i], tau[0], 2e-3, p), xn_common[i])
        e = dp_model.energy(x[i], p)
        assert isinstance(e, float) and e == pytest.approx(E[i], rel=1e-15)
    # a parameter vector works like BaseParams
    np.testing.assert_array_equal(dp_model.xdot(x, tau, p.to_vector()), xd)


def test_rollout_matches_rk4_steps():
    p = dp_model.load_shipped()
    rng = np.random.default_rng(6)
    taus = rng.uniform(-0.05, 0.05, size=(50, 2))
    x0 = np.array([1.0, 0.5, 0.0, 0.0])
    X1 = dp_model.rollout(x0, taus, 2.5e-3, p)
    X5 = dp_model.rollout(x0, taus, 2.5e-3, p, substeps=5)
    x1 = x5 = x0
    for k in range(50):
        x1 = dp_model.rk4_step(x1, taus[k], 2.5e-3, p)
        for _ in range(5):
            x5 = dp_model.rk4_step(x5, taus[k], 0.5e-3, p)
        np.testing.assert_allclose(X1[k + 1], x1, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(X5[k + 1], x5, rtol=1e-13, atol=1e-15)
    assert np.abs(X1 - X5).max() > 0                 # substeps matter


def _stiff_cell204() -> BaseParams:
    """The benchmark's cell 204 (inertias x 0.9, gravity x 1.1, friction x 2) of cell 203."""
    from dp_bringup.benchmark import cell_params, load_cells

    return cell_params(204, load_cells()[204])


@pytest.mark.parametrize("params", [dp_model.load_shipped(), _stiff_cell204()], ids=["203", "204"])
def test_friction_stiffness_matches_finite_differences_at_rest(params):
    """Fastest mode at rest (spec eps 0.05) from central differences of xdot in dq."""
    worst = 0.0
    for q2 in np.linspace(0.0, 2 * np.pi, 9)[:-1]:
        J = np.zeros((2, 2))
        for j in range(2):
            h = np.zeros(4)
            h[2 + j] = 1e-6
            x = np.array([0.3, q2, 0.0, 0.0])
            J[:, j] = (dp_model.xdot(x + h, np.zeros(2), params)[2:]
                       - dp_model.xdot(x - h, np.zeros(2), params)[2:]) / 2e-6
        worst = max(worst, np.abs(np.linalg.eigvals(J)).max())
    assert dp_model.friction_stiffness(params) == pytest.approx(worst, rel=1e-4)
    # RK4's real-axis stability limit is 2.785: a step of 2.9 / lambda amplifies, 2.5 / lambda damps
    lam = worst
    r = [1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24 for z in (-2.9, -dp_model.RK4_STABLE_Z)]
    assert abs(r[0]) > 1.0 > abs(r[1])
    n = dp_model.stable_rk4_substeps(0.02, params)
    assert 0.02 / n * lam <= dp_model.RK4_STABLE_Z < 0.02 / max(n - 1, 1e-9) * lam
    assert dp_model.stable_rk4_substeps(0.02, params, minimum=400) == 400


def test_cell204_model_is_stiffer_than_eight_steps_per_node():
    """Why the NMPC's step counts follow the model: 8 RK4 steps per 20-ms node (the configured
    minimum) are enough for cell 203 at the NMPC's eps 0.1 rad/s, not for cell 204."""
    assert dp_model.stable_rk4_substeps(0.02, dp_model.load_shipped(), 0.1, minimum=8) == 8
    assert dp_model.stable_rk4_substeps(0.02, _stiff_cell204(), 0.1, minimum=8) == 10
    assert dp_model.stable_rk4_substeps(0.0075, _stiff_cell204(), 0.1) == 4
