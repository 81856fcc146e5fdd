"""dp_sysid objective: windows, RK4 substeps, sensitivities, weighting, lag correction."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dp_model import load_shipped, rollout, wrap_angle
from dp_sysid.objective import (
    GRAVITY_M_S2,
    LinkLengthPrior,
    Objective,
    build_windows,
    link1_length_m,
    substeps_for,
)
from dp_sysid.trajectory import SysidError, Trajectory


def _sim(n: int = 300, q1: float = 1.2, seed: int = 0, name: str = "a") -> Trajectory:
    rng = np.random.default_rng(seed)
    dt = 0.006 + 0.001 * rng.random(n - 1)
    dt[50] = 0.03                                       # a network outlier step
    tau = np.zeros((n, 2))
    tau[:, 1] = 0.01 * np.sin(np.arange(n) * 0.05)
    p = load_shipped()
    x = rollout([q1, 0.1, 0.0, 0.0], tau[:-1], dt, p, substeps=8)
    t = np.concatenate([[0.0], np.cumsum(dt)])
    return Trajectory(t, x[:, :2] + 1e-4 * rng.standard_normal((n, 2)), x[:, 2:], tau,
                      {"name": name, "aborted": False})


@pytest.mark.unit
def test_substeps_and_windows():
    assert substeps_for(np.array([0.002, 0.0025, 0.006, 0.03]), 0.0025).tolist() == [1, 1, 3, 12]
    assert substeps_for(np.array([0.006, 0.03]), 0.0).tolist() == [1, 1]
    tr = _sim()
    ws = build_windows([tr], 80, 10, 0.0, 0.0025)
    assert ws.n_transitions == tr.n_transitions and ws.n_windows == 4      # 80, 80, 80, 59
    assert ws.counts[0]["substeps_max"] == 12
    w = np.hstack([b.data[7] for b in ws.batches])
    assert int((w > 0).sum()) == tr.n_transitions                        # one residual per step
    full = build_windows([tr], 100000, 10, 0.0, 0.0025)
    assert full.n_windows == 1 and full.n_transitions == tr.n_transitions
    with pytest.raises(SysidError, match="too short for one window"):
        build_windows([tr.truncated(5)], 80, 10)


@pytest.mark.unit
def test_cost_matches_rollout_and_gradient():
    tr = _sim()
    p = load_shipped().to_vector()
    ws = build_windows([tr], 100000, 10, 0.0, 0.0)                      # one full rollout
    obj = Objective(ws, math.radians(1.0), math.inf)
    xs = rollout(tr.x[0], tr.tau[:-1], tr.dt, p)
    e = np.degrees(wrap_angle(xs[1:, :2] - tr.q[1:]))
    assert obj.cost(p) == pytest.approx(0.5 * np.sum(e**2) / tr.n_transitions, rel=1e-9)
    ws80 = build_windows([tr], 80, 10, 0.0, 0.0025)
    obj = Objective(ws80, math.radians(1.0), 1.0)
    c, g, H = obj.gauss_newton(p)
    assert c == pytest.approx(obj.cost(p), rel=1e-12)
    r, J = obj.residual_jacobian(p)
    np.testing.assert_allclose(J.T @ J, H, rtol=1e-10, atol=1e-12 * np.abs(H).max())
    for j in (0, 3, 9):                                                 # P1, P4, cf2
        h = 1e-6 * abs(p[j])
        d = np.zeros_like(p)
        d[j] = h
        fd = (obj.cost(p + d) - obj.cost(p - d)) / (2 * h)
        assert fd == pytest.approx(g[j], rel=1e-4)


@pytest.mark.unit
def test_trajectory_weighting_and_lag():
    a, b = _sim(300, 1.2, 0, "a"), _sim(120, 0.8, 1, "b")
    ws = build_windows([a, b], 100000, 10, 0.0, 0.0025, weighting="trajectory")
    p = load_shipped().scaled(P4=1.02).to_vector()
    obj = Objective(ws, math.radians(1.0), math.inf)
    mse = [Objective(build_windows([t], 100000, 10, 0.0, 0.0025), math.radians(1.0), math.inf)
           .cost(p) for t in (a, b)]
    assert obj.cost(p) == pytest.approx(0.5 * (mse[0] + mse[1]), rel=1e-9)   # mean of the two
    lag = a.velocity_lag_corrected(0.003)
    k = 10
    w = 0.003 / a.dt[k]
    np.testing.assert_allclose(lag.dq[k], (1 - w) * a.dq[k] + w * a.dq[k + 1])
    np.testing.assert_array_equal(lag.dq[-1], a.dq[-1])
    assert a.velocity_lag_corrected(0.0) is a


def _noisy_start_velocities(seed: int = 0) -> tuple[Trajectory, Trajectory]:
    """A 4-s, 400-Hz swing under a multi-sine elbow torque: the exact trajectory and the same
    with 0.08 rad/s white noise on the velocities (a CloudPendulum velocity sensor)."""
    rng = np.random.default_rng(seed)
    n, dt = 1600, 0.0025
    k = np.arange(n)
    tau = np.zeros((n, 2))
    tau[:, 1] = 0.03 * np.sin(k * dt * 5.0) + 0.02 * np.sin(k * dt * 13.0 + 1.0)
    x = rollout([1.0, 0.3, 0.0, 0.0], tau[:-1], np.full(n - 1, dt), load_shipped(), substeps=6)
    t = k * dt
    exact = Trajectory(t, x[:, :2], x[:, 2:], tau, {"name": "exact", "aborted": False})
    noisy = Trajectory(t, x[:, :2], x[:, 2:] + 0.08 * rng.standard_normal((n, 2)), tau,
                       {"name": "noisy", "aborted": False})
    return exact, noisy


@pytest.mark.closed_loop
def test_free_anchors_gradient_is_that_of_the_projected_cost():
    exact, noisy = _noisy_start_velocities()
    ws = build_windows([noisy], 160, 160, 0.0, 0.0009)
    obj = Objective(ws, math.radians(1.0), 1.0, free_anchors=True)
    p = load_shipped().scaled(P1=1.003, P4=0.997, cf2=1.05).to_vector()  # small residuals: GN
    obj.fit_anchors(p, 30, tol=1e-12)
    c, g, H = obj.gauss_newton(p)
    r, J = obj.residual_jacobian(p)
    assert 0.5 * r @ r == pytest.approx(c, rel=1e-9)
    np.testing.assert_allclose(J.T @ J, H, rtol=1e-5, atol=1e-6 * np.abs(H).max())
    np.testing.assert_allclose(J.T @ r, g, rtol=1e-5, atol=1e-6 * np.abs(g).max())
    for j in (0, 3, 9):                                                 # P1, P4, cf2
        h = 1e-5 * abs(p[j])
        d = np.zeros_like(p)
        d[j] = h
        obj.fit_anchors(p + d, 30, tol=1e-12)
        cp = obj.cost(p + d)
        obj.fit_anchors(p - d, 30, tol=1e-12)
        cm = obj.cost(p - d)
        assert (cp - cm) / (2 * h) == pytest.approx(g[j], rel=1e-4)
    # At the true parameters the estimated initial states are the exact ones, not the noisy
    # measured ones (the noise is 0.08 rad/s).
    obj.reset_anchors()
    obj.fit_anchors(load_shipped().to_vector(), 30)
    x0 = np.hstack([b.x0 for b in ws.batches])
    x0_true = np.hstack([b.x0 for b in build_windows([exact], 160, 160, 0.0, 0.0009).batches])
    x0_meas = np.hstack([b.x0 for b in build_windows([noisy], 160, 160, 0.0, 0.0009).batches])
    assert np.abs(x0_meas[2:] - x0_true[2:]).max() > 0.1
    assert np.abs(x0[2:] - x0_true[2:]).max() < 0.02
    assert np.abs(x0[:2] - x0_true[:2]).max() < 1e-3


@pytest.mark.closed_loop
def test_free_anchors_remove_the_bias_of_noisy_start_velocities():
    from dp_sysid.config import FitConfig
    from dp_sysid.fit import fit

    _, noisy = _noisy_start_velocities(1)
    true = load_shipped()
    init = true.scaled(P1=1.05, P2=0.95, P3=1.05, P4=0.96, P5=1.04, P6=0.95)
    errs = {}
    for free in (False, True):
        cfg = FitConfig(window_steps=160, min_tail_steps=160, refine_window_steps=0, max_iter=60,
                        print_level=0, max_substep_s=0.0009, velocity_lag_s=0.0,
                        rest_velocity_rad_s=0.0, free_anchors=free)
        got = fit([noisy], init, cfg, progress=False).params.values()
        errs[free] = max(abs(got[n] / true.values()[n] - 1) for n in ("P1", "P2", "P3", "P4", "P5", "P6"))
    print("max inertia/gravity error, fixed vs free anchors:", errs)
    assert errs[True] < 0.003, errs
    assert errs[False] > 3 * errs[True], errs


@pytest.mark.unit
def test_link_length_prior_terms_against_the_formula_and_finite_differences():
    tr = _sim()
    p = load_shipped().to_vector()                     # cell 203: g P2 / P5 = 54.3 mm
    ws = build_windows([tr], 80, 10, 0.0, 0.0025)
    plain = Objective(ws, math.radians(1.0), 1.0)
    prior = LinkLengthPrior(0.050, 0.0005)
    obj = Objective(ws, math.radians(1.0), 1.0, prior=prior)
    assert link1_length_m(p) == pytest.approx(GRAVITY_M_S2 * 1.75e-4 / 3.16e-2)

    def z(v):                                          # the prior's residual, written out
        return (9.81 * v[1] / v[4] - 0.050) / 0.0005

    assert obj.cost(p) == pytest.approx(plain.cost(p) + 0.5 * z(p) ** 2, rel=1e-12)
    c0, g0, h0 = plain.gauss_newton(p)
    c, g, H = obj.gauss_newton(p)
    dz = np.zeros_like(p)
    for j in (1, 4):                                   # only P2 and P5 enter
        d = np.zeros_like(p)
        d[j] = 1e-6 * p[j]
        dz[j] = (z(p + d) - z(p - d)) / (2 * d[j])
    assert c == pytest.approx(c0 + 0.5 * z(p) ** 2, rel=1e-12)
    np.testing.assert_allclose(g - g0, z(p) * dz, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(H - h0, np.outer(dz, dz), rtol=1e-6, atol=1e-6 * np.abs(dz).max() ** 2)
    cd, gd, hd = obj.gauss_newton(p, prior=False)      # data alone, as the Fisher summary uses
    assert cd == c0 and np.array_equal(gd, g0) and np.array_equal(hd, h0)
    r, J = obj.residual_jacobian(p)
    r0, J0 = plain.residual_jacobian(p)
    assert r.size == r0.size + 1 and r[-1] == pytest.approx(z(p), rel=1e-12)
    np.testing.assert_allclose(J[-1], dz, rtol=1e-6, atol=1e-9)
    with pytest.raises(SysidError, match="link1_length_sd_m"):
        LinkLengthPrior(0.05, 0.0)
    with pytest.raises(SysidError, match="link1_length_m"):
        LinkLengthPrior(-0.05, 0.001)
