"""Unit tests of dp_estimator.VelocityEstimator on synthetic samples (no ROS)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dp_estimator import EstimatorConfig, VelocityEstimator
from dp_model import load_shipped, rollout, wrap_angle

pytestmark = pytest.mark.unit

METHODS = ("fused", "kinematic", "kalman", "seed")


def _est(method: str) -> VelocityEstimator:
    return VelocityEstimator(EstimatorConfig(method=method))


@pytest.fixture(scope="module")
def spinning():
    """3 s of the model at 400 Hz spinning over the top ~10 times: t (n,), x (n, 4), tau (2,)."""
    dt = 0.0025
    n = 1200
    tau = np.array([0.01, 0.0])
    x = rollout([0.0, 0.0, 25.0, 0.0], np.tile(tau, (n - 1, 1)), dt, load_shipped(), substeps=2)
    return np.arange(n) * dt, x, tau


def test_default_is_the_kalman_filter_with_one_reading_age_for_both_filters():
    c = EstimatorConfig()
    assert c.method == "kalman" and VelocityEstimator().config.method == "kalman"
    assert c.sigma_age_s == c.kin_sigma_age_s > 0.0    # one sensor, one age (decision 0064)
    with pytest.raises(ValueError):
        EstimatorConfig(method="magic")


@pytest.mark.parametrize("method", METHODS)
def test_unwraps_many_turns(method, spinning):
    t, x, tau = spinning
    turns = np.abs(x[-1, 0:2] - x[0, 0:2]) / (2 * math.pi)
    assert turns.max() > 5, turns
    est = _est(method)
    q_out = np.empty((t.size, 2))
    dq_out = np.empty((t.size, 2))
    for k in range(t.size):
        q_out[k], dq_out[k] = est.update(t[k], wrap_angle(x[k, 0:2]), x[k, 2:4], tau)
        assert not est.rejected
    assert np.abs(q_out - x[:, 0:2]).max() < 0.01
    assert np.all(np.abs(np.diff(q_out, axis=0)) < 0.2)        # no 2 pi jumps
    tol = 3.0 if method == "seed" else 1.0      # the filters assume a hardware lag; seed lags
    assert np.abs(dq_out[5:] - x[5:, 2:4]).max() < tol


@pytest.mark.parametrize("method", METHODS)
def test_repeated_and_backward_samples(method):
    est = _est(method)
    est.update(0.0, [0.1, 0.2], [1.0, -1.0])
    q1, dq1 = est.update(0.005, [0.105, 0.195], [1.0, -1.0])
    q2, dq2 = est.update(0.005, [0.106, 0.190], [1.2, -1.3])    # dt = 0
    assert est.status == "repeat" and not est.rejected
    np.testing.assert_array_equal(q1, q2)
    np.testing.assert_array_equal(dq1, dq2)
    q3, dq3 = est.update(0.004, [0.2, 0.1], [5.0, 5.0])         # dt < 0
    assert np.all(np.isfinite(dq3))
    np.testing.assert_array_equal(dq1, dq3)
    q4, dq4 = est.update(0.010, [0.110, 0.190], [1.0, -1.0])    # continues normally
    assert est.status == "ok" and np.all(np.abs(dq4 - [1.0, -1.0]) < 0.5)


@pytest.mark.parametrize("method", METHODS)
def test_gap_does_not_spike(method):
    est = _est(method)
    w = np.array([2.0, -3.0])
    t = 0.0
    for _ in range(40):
        est.update(t, wrap_angle(w * t), w)
        t += 0.005
    t += 0.100                                       # 100 ms gap; position moved a lot meanwhile
    _, dq = est.update(t, wrap_angle(w * t + np.array([0.8, -0.9])), w)
    assert est.status == "gap"
    np.testing.assert_allclose(dq, w)                # re-initialised from the hardware velocity
    t += 0.005
    _, dq = est.update(t, wrap_angle(w * t + np.array([0.8, -0.9])), w)
    assert np.all(np.abs(dq - w) < 1.0)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("bad", [
    ([math.nan, 0.0], [0.0, 0.0]),
    ([0.0, 0.0], [0.0, math.inf]),
    ([1e9, 0.0], [0.0, 0.0]),
    ([0.0, 0.0], [500.0, 0.0]),
])
def test_bad_sample_rejected_last_good_kept(method, bad):
    est = _est(method)
    for k in range(10):
        q_good, dq_good = est.update(0.005 * k, [0.01 * k, 0.0], [2.0, 0.0])
    q, dq = est.update(0.050, *bad)
    assert est.rejected and est.status == "rejected"
    np.testing.assert_array_equal(q, q_good)
    np.testing.assert_array_equal(dq, dq_good)
    q, dq = est.update(0.055, [0.11, 0.0], [2.0, 0.0])
    assert not est.rejected and np.all(np.isfinite(dq)) and abs(dq[0] - 2.0) < 1.0
    assert est.counters.rejected == 1


def test_nan_torque_ignored():
    est = _est("kalman")
    est.update(0.0, [0.0, 0.0], [0.0, 0.0], [0.0, 0.01])
    _, dq = est.update(0.005, [0.0, 0.0], [0.0, 0.0], [math.nan, math.nan])
    assert not est.rejected and np.all(np.isfinite(dq))


def test_kalman_uses_applied_torque():
    """Same samples, different torque: the model prediction must see the torque."""
    outs = []
    for tau in ([0.0, 0.0], [0.0, 0.1]):
        est = _est("kalman")
        for k in range(4):
            _, dq = est.update(0.005 * k, [0.0, 0.0], [0.0, 0.0], tau)
        outs.append(dq)
    assert outs[1][1] > outs[0][1] + 1e-3


def test_set_params_predicts_like_an_estimator_built_with_them():
    """After ``set_params`` (the model adopted online) the estimate converges to that of an
    estimator constructed with those parameters, and differs from keeping the old model."""
    import dp_model
    from dp_estimator import EstimatorConfig, VelocityEstimator

    new = dp_model.load_shipped().scaled(P1=1.1, P2=0.9, P4=1.1, cf2=2.0)
    rng = np.random.default_rng(0)
    t = np.arange(400) * 0.0025
    q = np.c_[0.8 * np.sin(3 * t), 1.2 * np.sin(5 * t + 0.3)]
    dq = np.c_[2.4 * np.cos(3 * t), 6.0 * np.cos(5 * t + 0.3)] + rng.normal(0, 0.05, (400, 2))
    tau = np.c_[np.zeros(400), 0.03 * np.sin(7 * t)]
    a = VelocityEstimator(EstimatorConfig(method="kalman"))
    b = VelocityEstimator(EstimatorConfig(method="kalman"), params=new)
    c = VelocityEstimator(EstimatorConfig(method="kalman"))
    for k in range(200):
        a.update(t[k], q[k], dq[k], tau[k])
        c.update(t[k], q[k], dq[k], tau[k])
    a.set_params(new)
    diff_c = 0.0
    for k in range(200, 400):
        ea = a.update(t[k], q[k], dq[k], tau[k])
        ec = c.update(t[k], q[k], dq[k], tau[k])
        diff_c = max(diff_c, float(np.abs(ea[1] - ec[1]).max()))
    for k in range(400):
        b_state = b.update(t[k], q[k], dq[k], tau[k])
    assert diff_c > 1e-4                       # the new model changes the estimate
    # After the switch the two filters converge to the same estimate (same model, same data).
    np.testing.assert_allclose(ea[1], b_state[1], atol=5e-3)


def test_prediction_substeps_follow_the_model_friction_stiffness():
    """With the benchmark's cell-204 model (friction x 2, inertias x 0.9: fastest mode 2387 1/s
    at eps 0.05) one 2.5-ms RK4 step is outside RK4's stability interval; the filter splits it.
    At rest with 0.1 rad/s hardware-velocity noise, its elbow-velocity estimate is then calmer
    than with the single unstable step."""
    import dp_model
    from dp_bringup.benchmark import cell_params, load_cells

    p204 = cell_params(204, load_cells()[204])
    lam = dp_model.friction_stiffness(p204)
    assert 0.0025 * lam > dp_model.RK4_STABILITY_LIMIT

    def rest_std(single_step: bool) -> np.ndarray:
        # the Kalman filter alone with its own lag state (the regression's lag is not the point)
        e = VelocityEstimator(EstimatorConfig(method="kalman", lag_source="filter"), params=p204)
        assert e._max_substep_s * lam < dp_model.RK4_STABILITY_LIMIT
        if single_step:
            e._max_substep_s = 0.005                       # the configured bound alone
        rng = np.random.default_rng(0)
        dq = [e.update(k * 0.0025, rng.normal(0, 5e-4, 2), rng.normal(0, 0.1, 2), np.zeros(2))[1]
              for k in range(800)]
        return np.std(dq[100:], axis=0)

    split, single = rest_std(False), rest_std(True)
    assert split[1] < 0.8 * single[1], (split, single)
    # the shipped cell-203 model keeps one step per 400-Hz update (no extra cost)
    assert VelocityEstimator(EstimatorConfig(method="kalman"))._max_substep_s > 0.0025


@pytest.mark.parametrize(("substeps", "age_sd"), [(1, 0.0), (3, 0.0), (12, 0.0), (3, 0.001)])
def test_chained_prediction_jacobian_equals_the_differentiated_composed_map(substeps, age_sd):
    """The EKF step chains the substeps' Jacobians at run time; an independent computation,
    CasADi's Jacobian of the expanded ``substeps``-step RK4 map, gives the same prediction and
    covariance (the same Q(dt) and correction written out here). A reading age of SD ``age_sd``
    adds age_sd^2 g g^T to R, g = [dq, ddq] at the prediction (the measurement's rate)."""
    import casadi as ca

    from dp_estimator.estimator import _ekf_function
    from dp_model import multi_step_function, xdot_function

    p = load_shipped("cell203").to_vector()
    rng = np.random.default_rng(substeps)
    x = np.array([2.0, -0.4, 3.0, -5.0]) + rng.normal(0, 0.1, 4)
    A = rng.normal(0, 0.05, (4, 4))
    P = A @ A.T + 1e-4 * np.eye(4)
    tau, h, qn = np.array([0.04, 0.0]), 0.001, np.array([10.0, 30.0])
    z = x + rng.normal(0, 0.01, 4)
    rn, lag = np.array([0.002, 0.002, 1.2, 1.2]), 0.003
    step = _ekf_function(substeps)
    x_post, P_post, innov, _ = (np.array(v) for v in step(x, P, tau, h, z, qn, rn, lag, p, age_sd))

    xs = ca.SX.sym("x", 4)
    m = multi_step_function(substeps)(xs, tau, h, p)
    x_pred = np.array(ca.Function("f", [xs], [m])(x)).ravel()
    F = np.array(ca.Function("J", [xs], [ca.jacobian(m, xs)])(x))
    dt = substeps * h
    Q = np.zeros((4, 4))
    for j in range(2):
        s2 = qn[j] ** 2
        Q[j, j], Q[j + 2, j + 2] = s2 * dt**3 / 3, s2 * dt
        Q[j, j + 2] = Q[j + 2, j] = s2 * dt**2 / 2
    Pp = F @ P @ F.T + Q
    zs = ca.vertcat(xs[0:2], xs[2:4] - lag * xdot_function()(xs, tau, p)[2:4])
    z_pred = np.array(ca.Function("h", [xs], [zs])(x_pred)).ravel()
    H = np.array(ca.Function("H", [xs], [ca.jacobian(zs, xs)])(x_pred))
    acc = np.array(xdot_function()(x_pred, tau, p)).ravel()[2:4]
    g = np.concatenate([x_pred[2:4], acc])
    R = np.diag(rn**2) + age_sd**2 * np.outer(g, g)
    S = H @ Pp @ H.T + R
    K = np.linalg.solve(S, H @ Pp).T
    np.testing.assert_allclose(innov.ravel(), z - z_pred, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(x_post.ravel(), x_pred + K @ (z - z_pred), rtol=1e-9, atol=1e-12)
    IKH = np.eye(4) - K @ H
    P_ref = IKH @ Pp @ IKH.T + K @ R @ K.T
    np.testing.assert_allclose(P_post, 0.5 * (P_ref + P_ref.T), rtol=1e-8, atol=1e-14)


def test_every_step_up_to_the_gap_is_built_before_the_first_sample():
    """A long sample interval (a stalled graph) must not build a CasADi function inside the
    control loop: that cost ~13 ms per substep and made the next interval long too."""
    e = VelocityEstimator(EstimatorConfig(method="kalman"))
    built = set(e._fns)
    n_gap = math.ceil(e.config.gap_s / e._max_substep_s - 1e-9)
    assert built == set(range(1, n_gap + 1))
    e.update(0.0, np.array([0.1, 0.0]), np.zeros(2), np.zeros(2))
    t = 0.0
    for dt in (0.0025, 0.0025, 0.01, 0.049, 0.0025, 0.03):
        t += dt
        e.update(t, np.array([0.1, 0.0]), np.zeros(2), np.zeros(2))
        assert e.status == "ok"
    assert set(e._fns) == built


@pytest.mark.parametrize("estimate_lag", [True, False])
def test_compiled_steps_give_the_virtual_machines_estimates_bit_for_bit(estimate_lag):
    """``codegen`` (the default) runs the EKF steps of up to COMPILED_SUBSTEPS substeps and the
    kinematic step as C; longer steps stay in CasADi's virtual machine.  On a jittered record
    with gaps of several substeps, gated positions and a reset, every estimate and the lag
    equal the virtual machine's exactly (the control loop's results must not depend on it)."""
    from dp_estimator.estimator import COMPILED_SUBSTEPS, compiled_steps

    if not compiled_steps(estimate_lag):
        pytest.skip("no C compiler: nothing compiled to compare")
    ests = [VelocityEstimator(EstimatorConfig(codegen=c, estimate_lag=estimate_lag))
            for c in (True, False)]
    assert ests[0]._fns[1].fn.class_name() == "External" and not ests[1]._fns[1].fn.class_name() == "External"
    assert not ests[0]._fns[COMPILED_SUBSTEPS + 1].fn.class_name() == "External"
    rng = np.random.default_rng(3)
    n = 3000
    dt = 0.0025 + 0.0004 * rng.standard_normal(n)
    dt[[500, 1500]] = [0.012, 0.03]                       # 5 and 12 substeps: compiled, then not
    t = np.cumsum(dt)
    q = np.c_[2 * np.sin(3 * t), np.cos(5 * t)] + 1e-3 * rng.standard_normal((n, 2))
    dq = np.c_[6 * np.cos(3 * t), -5 * np.sin(5 * t)] + 0.1 * rng.standard_normal((n, 2))
    q[1000, 0] += 0.05                                    # gated
    q[2000, 1] += 1.0                                     # reset
    tau = 0.05 * np.sin(7 * t)
    for k in range(n):
        outs = [e.update(t[k], q[k], dq[k], [tau[k], 0.0]) for e in ests]
        for a, b in zip(outs[0], outs[1], strict=True):
            np.testing.assert_array_equal(a, b)
        assert ests[0].lag_s == ests[1].lag_s and ests[0].status == ests[1].status, k
    assert ests[0].counters.as_dict() == ests[1].counters.as_dict()
    assert ests[0].counters.gated >= 1 and ests[0].counters.resets >= 1


def test_kinematic_ignores_the_torque():
    """The default filter does not use the torque: a torque timing error cannot move it."""
    outs = []
    for tau in ([0.0, 0.0], [0.0, 0.1]):
        est = _est("kinematic")
        for k in range(6):
            _, dq = est.update(0.0025 * k, [0.001 * k, 0.0], [0.4, 0.0], tau)
        outs.append(dq)
    np.testing.assert_array_equal(outs[0], outs[1])


def test_kinematic_compensates_the_hardware_lag():
    """A ramp of velocity (constant acceleration 40 rad/s^2), hardware velocity 1.5 ms late (the
    configured lag), exact positions: the estimate converges to the true velocity, much closer
    than the hardware value (off by 0.06 rad/s)."""
    est = _est("kinematic")
    lag, a = est.config.kin_hw_lag_s, 40.0
    for k in range(400):
        t = 0.0025 * k
        _, dq = est.update(t, [0.5 * a * t * t, 0.0], [a * (t - lag), 0.0])
    assert abs(dq[0] - a * t) < 0.1 * a * lag, dq


@pytest.mark.parametrize("sigma_age", [0.0, 0.001])
def test_kinematic_filter_step_equals_the_bank_through_gates_resets_and_the_lag_clip(sigma_age):
    """The estimator's CasADi step and the tuning's NumPy bank, one filter, on a jittered record
    with a gated position, a reset and a lag estimate driven into its bound: the same gates,
    resets and estimates (4e-13 measured), with and without the shared reading age."""
    from dp_estimator.kinematic import KinematicBank, KinematicFilter

    args = (300.0, 0.002, 0.0005, 0.05, 0.003)
    kw = dict(gate=8.0, reset_rad=0.5, lag_rate=1e-3, sigma_lag0=1e-3, max_lag_s=0.01,
              sigma_age=sigma_age)
    bank, filt = KinematicBank(*args, **kw), KinematicFilter(*args, **kw)
    rng = np.random.default_rng(0)
    n = 8000
    t = np.cumsum(0.0025 + 0.0003 * rng.standard_normal(n))
    q = np.c_[2 * np.sin(3 * t), np.cos(5 * t)] + 1e-3 * rng.standard_normal((n, 2))
    dq = np.c_[6 * np.cos(3 * t), -5 * np.sin(5 * t)] + 0.1 * rng.standard_normal((n, 2))
    q[4000, 0] += 0.05                                  # gated
    q[6000, 1] += 1.0                                   # reset
    for f in (bank, filt):
        f.init(q[0], dq[0])
    gated = resets = 0
    for k in range(1, n):
        np.testing.assert_allclose(filt.step(t[k] - t[k - 1], q[k], dq[k]),
                                   bank.step(t[k] - t[k - 1], q[k], dq[k]), rtol=0, atol=1e-9)
        assert np.array_equal(filt.gated, bank.gated) and np.array_equal(filt.resets, bank.resets), k
        gated += int(bank.gated.sum())
        resets += int(bank.resets.sum())
    assert gated >= 1 and resets >= 1
    np.testing.assert_allclose(filt.x, bank.x, rtol=0, atol=1e-9)
    if sigma_age == 0.0:
        assert bank.x[0, 1, 3] == filt.x[0, 1, 3] == 0.01   # the lag held at its bound
    np.testing.assert_allclose(filt.P, bank.P, rtol=1e-8, atol=1e-15)
    with pytest.raises(ValueError, match="one filter"):
        KinematicFilter([300.0, 400.0], *args[1:], **kw)


def _aged_record(age_max_s: float, n: int = 4000, seed: int = 1):
    """Two joints moving at up to 20 rad/s, both read at one age ~ U(0, age_max_s) per sample;
    hardware velocity 3 ms behind, 0.05 rad/s noise. (t, q, dq_hw, true dq at the stamp)."""
    rng = np.random.default_rng(seed)
    t = 0.0025 * np.arange(n)

    def q_of(s):
        return np.c_[3 * np.sin(5 * s) + 0.3 * s, 2.5 * np.sin(8 * s + 1)]

    def dq_of(s):
        return np.c_[15 * np.cos(5 * s) + 0.3, 20 * np.cos(8 * s + 1)]

    a = age_max_s * rng.random(n)
    return t, q_of(t - a), dq_of(t - a - 0.003) + 0.05 * rng.standard_normal((n, 2)), dq_of(t)


def test_a_shared_reading_age_beats_the_same_noise_per_joint():
    """Both joints read at one random age per sample (the real recordings: the two joints'
    implied ages correlate 0.97-0.99, decision 0050). Modelled as one age for both, the velocity
    error p95 is 0.42 rad/s, per joint with the same SD 0.50, not at all 0.88 (measured); with no
    age the shared model costs 6 % (0.096 against 0.091)."""
    from dp_estimator.kinematic import KinematicBank, replay_bank

    def p95s(age_max_s):
        t, q, dq_hw, truth = _aged_record(age_max_s)
        bank = KinematicBank(3000.0, 0.01, [0.0, 0.0007, 0.0], 1.0, 0.0015, lag_rate=5e-5,
                             sigma_lag0=5e-4, sigma_age=[0.0, 0.0, 0.0007])
        v = replay_bank(bank, t, q, dq_hw, 0.05)
        return [float(np.percentile(np.abs(vi[200:] - truth[200:]), 95)) for vi in v]

    none, per_joint, shared = p95s(0.0025)
    assert shared < 0.9 * per_joint and shared < 0.55 * none, (none, per_joint, shared)
    none0, _, shared0 = p95s(0.0)
    assert shared0 < 1.1 * none0, (none0, shared0)


@pytest.mark.parametrize("age_max_s, expected_sd_s", [(0.0, 0.0), (0.0025, 0.00075)])
def test_step_0_recovers_the_age_sd_a_record_was_made_with(age_max_s, expected_sd_s):
    """The maximum likelihood of the innovations (``tuning.age_sd_ml``) on records read at ages
    ~ U(0, A): no age for A = 0; for A = 2.5 ms (SD 0.72 ms) the grid's nearest value, 0.75 ms."""
    import itertools
    import types

    from dp_estimator.tuning import age_loglik, age_sd_ml

    grid = tuple(itertools.product((3000.0,), (0.0003, 0.003),
                                   (0.0, 0.0005, 0.00075, 0.001, 0.0015)))
    recs = []
    for seed in (1, 2):
        t, q, dq_hw, _ = _aged_record(age_max_s, 2000, seed)
        recs.append(types.SimpleNamespace(t=t, q=q, dq=dq_hw))
    sd, best = age_sd_ml(age_loglik(recs, grid=grid), grid)
    assert sd == expected_sd_s, best
    with pytest.raises(ValueError):
        age_sd_ml(np.zeros((0, len(grid))), grid, rows=[])


@pytest.mark.parametrize("sigma_age", [0.0, 0.0007])
def test_the_joints_are_coupled_only_through_the_reading_age(sigma_age):
    """Without the age the 8-state filter is two independent 4-state ones (cross covariance
    exactly 0), with it the joints' covariance is not."""
    from dp_estimator.kinematic import KinematicBank, replay_bank

    t, q, dq_hw, _ = _aged_record(0.0025, n=400)
    bank = KinematicBank(3000.0, 0.01, 0.0, 1.0, 0.0015, lag_rate=5e-5, sigma_lag0=5e-4,
                         sigma_age=sigma_age)
    replay_bank(bank, t, q, dq_hw, 0.05)
    cross = np.abs(bank.P[0, :4, 4:]).max()
    assert (cross == 0.0) if sigma_age == 0.0 else (cross > 0.0), cross


@pytest.mark.parametrize("lag_source", ["filter", "regression"])
def test_kinematic_bank_row_equals_the_estimator(lag_source):
    """The tuning's batched NumPy filter (one row per candidate) gives the estimator's output
    (``KinematicFilter``, the same step as one CasADi function) to 1e-9, with either lag source."""
    from dp_estimator.tuning import TUNING_GRID, candidate_config, grid_velocities

    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.002, 0.012, 300))
    t[50] = t[49]                                       # a repeated sample
    t[120:] += 0.08                                     # a gap
    q = np.c_[np.sin(4 * t), 0.5 * np.cos(7 * t)] + rng.normal(0, 1e-3, (300, 2))
    dq = np.c_[4 * np.cos(4 * t), -3.5 * np.sin(7 * t)] + rng.normal(0, 0.1, (300, 2))
    cands = [TUNING_GRID[0], TUNING_GRID[77], TUNING_GRID[-1],
             (*TUNING_GRID[77][:4], 0.0, 0.0)]                     # the last: lag fixed
    base = EstimatorConfig(method="kinematic", lag_source=lag_source)
    v = grid_velocities(t, q, dq, cands, base)
    for i, c in enumerate(cands):
        est = VelocityEstimator(candidate_config(c, base))
        out = np.array([est.update(t[k], q[k], dq[k])[1] for k in range(t.size)])
        np.testing.assert_allclose(out, v[i], rtol=0, atol=1e-9)   # unwrapping order only


def _jittered_motion(n: int = 600, seed: int = 0):
    """Stamps with CloudPendulum-like jitter (2.5 ms, some 10-40-ms steps) and smooth motion."""
    rng = np.random.default_rng(seed)
    h = np.full(n, 0.0025)
    h[rng.choice(n, 12, replace=False)] = rng.uniform(0.01, 0.04, 12)
    t = np.cumsum(h)
    q = np.c_[0.8 * np.sin(3 * t), 1.2 * np.sin(5 * t + 0.3)]
    dq = np.c_[2.4 * np.cos(3 * t), 6.0 * np.cos(5 * t + 0.3)] + rng.normal(0, 0.05, (n, 2))
    tau = np.c_[np.zeros(n), 0.03 * np.sin(7 * t)]
    return t, q, dq, tau


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("m", [1, 3])
def test_a_measurement_delay_is_filtered_at_the_values_own_stamps(method, m):
    """Sample k stamped t_k carries the values of sample k - m, as SimPlant's
    ``measurement_latency_steps`` and a late platform reading do, while the torque given with it
    is the one applied just now: told the delay, the estimator gives exactly what it gives on the
    values at their own stamps with their own torques; not told, it differs (every step before
    a late sample is mis-timed under jitter)."""
    t, q, dq, tau = _jittered_motion()
    ref = VelocityEstimator(EstimatorConfig(method=method))
    told = VelocityEstimator(EstimatorConfig(method=method, measurement_delay_samples=m))
    blind = VelocityEstimator(EstimatorConfig(method=method))
    want = [ref.update(t[j], q[j], dq[j], tau[j])[1] for j in range(len(t))]
    worst_told = worst_blind = 0.0
    for k in range(len(t)):
        j = max(0, k - m)
        got = told.update(t[k], q[j], dq[j], tau[k])[1]
        off = blind.update(t[k], q[j], dq[j], tau[k])[1]
        if k >= m:
            worst_told = max(worst_told, float(np.abs(got - want[j]).max()))
            worst_blind = max(worst_blind, float(np.abs(off - want[j]).max()))
    assert worst_told == 0.0
    assert worst_blind > 0.05


def test_set_measurement_delay_switches_without_a_lost_step_and_rejects_bad_values():
    t, q, dq, tau = _jittered_motion()
    a = VelocityEstimator()
    ref = VelocityEstimator()
    m, k_switch = 2, 300
    for k in range(len(t)):
        if k == k_switch:
            a.set_measurement_delay(m)
        j = max(0, k - m)          # late all along; told so at the switch (the startup's hand-over)
        out = a.update(t[k], q[j], dq[j], tau[k])
        if k >= k_switch:
            assert a.status == "ok", (k, a.status)   # no repeat, gap or reset at the switch
    np.testing.assert_allclose(out[1], [ref.update(t[i], q[i], dq[i], tau[i])[1]
                                        for i in range(len(t) - m)][-1], atol=0.05)
    assert a.measurement_delay_samples == m
    before = a.estimate[1]
    np.testing.assert_array_equal(a.update(t[-3], q[-5], dq[-5], tau[-3])[1], before)  # out of order
    assert a.status == "repeat"
    for bad in (-1, 17, 1.5, True, "2"):
        with pytest.raises(ValueError, match="measurement_delay_samples"):
            a.set_measurement_delay(bad)
    with pytest.raises(ValueError, match="measurement_delay_samples"):
        EstimatorConfig(measurement_delay_samples=-1)
    b = VelocityEstimator()
    b.update(0.0, [0.0, 0.0], [0.0, 0.0])
    b.set_config(EstimatorConfig(measurement_delay_samples=3))   # changeable at run time
    assert b.measurement_delay_samples == 3


def test_the_lag_state_filter_with_a_known_lag_is_the_plain_filter_reading_age_and_all():
    """With the lag's variance and random walk zero, the lag-state EKF step is the plain step at
    that lag: the reading age's correlated noise enters both the same way."""
    from dp_estimator.estimator import _ekf_function, _ekf_lag_function

    p = load_shipped("cell203").to_vector()
    x = np.array([0.3, -1.2, 8.0, -14.0])
    P = np.diag([1e-5, 2e-5, 0.3, 0.5])
    tau, h, qn = np.array([0.05, 0.0]), 0.0025, np.array([20.0, 40.0])
    z = np.array([0.32, -1.23, 7.5, -13.0])
    rn, lag, age = np.array([0.002, 0.002, 1.2, 1.2]), 0.002, 0.001
    plain = [np.array(v) for v in _ekf_function(2)(x, P, tau, h, z, qn, rn, lag, p, age)]
    Pa = np.zeros((5, 5))
    Pa[:4, :4] = P
    aug = [np.array(v) for v in _ekf_lag_function(2)(np.append(x, lag), Pa, tau, h, z, qn, rn, 0.0, p, age)]
    np.testing.assert_allclose(aug[0].ravel()[:4], plain[0].ravel(), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(aug[1][:4, :4], plain[1], rtol=1e-8, atol=1e-14)
    without = np.array(_ekf_function(2)(x, P, tau, h, z, qn, rn, lag, p, 0.0)[0]).ravel()
    assert np.abs(without - plain[0].ravel()).max() > 1e-3     # the age does move the estimate


def test_the_model_error_schedule_acts_only_above_the_slow_speed():
    """``sigma_acc_fast_factor``: the same estimates as a constant white acceleration while both
    joints are below ``fuse_speed_rad_s[0]``, others once a joint is fast."""
    dt, n = 0.0025, 400
    p = load_shipped()
    for q0, v0, same in ((0.1, 0.3, True), (0.3, 20.0, False)):
        x = rollout([q0, -0.05, v0, 0.0], np.zeros((n - 1, 2)), dt, p, substeps=2)
        if same:
            assert np.abs(x[:, 2:]).max() < 1.5      # the slow case stays below 2 rad/s
        out = []
        for factor in (1.0, 4.0):
            est = VelocityEstimator(EstimatorConfig(sigma_acc_fast_factor=factor))
            r = np.random.default_rng(11)
            out.append(np.array([est.update(k * dt, x[k, :2] + r.normal(0, 1e-3, 2),
                                            x[k, 2:] + r.normal(0, 0.1, 2), np.zeros(2))[1]
                                 for k in range(n)]))
        diff = np.abs(out[0] - out[1]).max()
        assert (diff == 0.0) if same else (diff > 1e-3), (v0, diff)
