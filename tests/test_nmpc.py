"""SQP-RTI NMPC: QP correctness against independent computations, angle branches, bad input."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

import dp_model
from dp_nmpc import RtiController, Status, load_config
from dp_nmpc.condensing import build_preparation, build_stage_linearisation
from dp_reference.reference_file import ReferenceFileError, shipped_reference_path

P = dp_model.load_shipped()


def _upright_reference(n: int = 100) -> tuple[np.ndarray, np.ndarray]:
    X = np.tile(np.array([[np.pi, 0.0, 0.0, 0.0]]).T, (1, n))
    return X, np.zeros((2, n - 1))


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


@pytest.mark.unit
@pytest.mark.parametrize("shooting", ["single", "multiple"])
def test_condensed_qp_equals_direct_linearised_problem(shooting):
    """Condensed H, g, F and velocity rows reproduce the stage-wise linearised OCP exactly."""
    N, active, sub = 5, [1], 2
    prep, L = build_preparation(N, active, sub, 0.5, shooting == "single", m=2 * N)
    stage = build_stage_linearisation(active, sub, 0.5)
    rng = np.random.default_rng(3)
    xbar = rng.normal(size=(4, N + 1))
    ubar = rng.normal(size=(1, N)) * 0.05
    xref = rng.normal(size=(4, N + 1)) * 3
    uref = rng.normal(size=(1, N)) * 0.05
    Q, Qf, R = np.array([120, 50, 2, 2.0]), rng.normal(size=(4, 4)), np.array([0.05])
    Qf = Qf @ Qf.T + np.eye(4)
    w = np.concatenate([Q, Qf.ravel(order="F"), R, [1e5, 1e3, 20.0, 0.02]])
    out = dict(zip(prep.name_out(), [np.array(o) for o in prep(xbar, ubar, xref, uref,
                                                                P.to_vector(), w)], strict=True))
    xs = out["xbar_sim"]
    d = rng.normal(size=4) * 0.01

    def direct(du: np.ndarray) -> tuple[float, np.ndarray]:
        dx = [d]
        for k in range(N):
            f, A, B = (np.array(v) for v in stage(xs[:, k], ubar[:, k], P.to_vector(), 0.02))
            dx.append(A @ dx[k] + B @ du[k:k + 1] + f.ravel() - xs[:, k + 1])
        cost = 0.0
        for k in range(1, N + 1):
            e = np.concatenate([_wrap(xs[:2, k] - xref[:2, k]), xs[2:, k] - xref[2:, k]]) + dx[k]
            W = Qf if k == N else np.diag(Q)
            cost += 0.5 * e @ W @ e
        eu = ubar[0] + du - uref[0]
        cost += 0.5 * R[0] * eu @ eu
        vel = np.concatenate([(xs[:, k] + dx[k])[2:] for k in range(1, N + 1)])
        return cost, vel

    du = rng.normal(size=N) * 0.01
    c1, vel = direct(du)
    c0, vel0 = direct(np.zeros(N))
    g = out["g0"].ravel() + out["F"] @ d
    assert c1 - c0 == pytest.approx(0.5 * du @ out["H"] @ du + g @ du, rel=1e-9)
    np.testing.assert_allclose(out["Vc"].ravel() + out["CV"] @ d + out["Gv"] @ du, vel,
                               atol=1e-10)
    if shooting == "single":  # no gaps: the linearisation trajectory is a model simulation
        f_prev = xs[:, 0]
        for k in range(N):
            f_prev = np.array(stage(f_prev, ubar[:, k], P.to_vector(), 0.02)[0]).ravel()
            np.testing.assert_allclose(xs[:, k + 1], f_prev, atol=1e-12)


@pytest.mark.unit
@pytest.mark.parametrize("robot", ["acrobot", "pendubot"])
def test_feedback_qp_matches_reference_solver(robot):
    """Each DAQP solution equals qpOASES on the same QP (solvers can fail silently)."""
    X, U = _upright_reference()
    c = RtiController(P, X, U, 0.02, load_config(robot))
    L = c.layout
    ref_solver = ca.conic("check", "qpoases", {"h": ca.Sparsity.dense(L.nv, L.nv),
                                               "a": ca.Sparsity.dense(L.nc, L.nv)},
                          {"printLevel": "none"})
    rng = np.random.default_rng(0)
    x = np.array([np.pi - 0.05, 0.05, 0.3, -0.4])
    for k in range(20):
        xk = x + rng.normal(size=4) * [0.02, 0.02, 0.5, 0.5]
        u, info = c.feedback(0.0025 * k, xk)
        qi = {nm: c._qp.inputs[i].copy() for i, nm in enumerate(c._qp_fn.name_in())}
        sol = ref_solver(h=qi["h"].reshape(L.nv, L.nv, order="F"), g=qi["g"],
                         a=qi["a"].reshape(L.nc, L.nv, order="F"), lba=qi["lba"], uba=qi["uba"],
                         lbx=qi["lbx"], ubx=qi["ubx"])
        np.testing.assert_allclose(c._qp_x, np.array(sol["x"]).ravel(), atol=1e-7)
        assert info.status == Status.OK
        c.prepare()


@pytest.mark.closed_loop
def test_branch_cut_state_shifted_by_two_pi_gives_same_command():
    """Continuous angles near q1 = +-pi: x and x + 2 pi k give identical commands."""
    X, U = _upright_reference()
    for robot in ("acrobot", "pendubot"):
        cfg = load_config(robot)
        base = np.array([np.pi - 0.02, 0.03, 0.1, -0.2])
        commands = []
        for shift in (0.0, 2 * np.pi, -2 * np.pi, 4 * np.pi):
            c = RtiController(P, X, U, 0.02, cfg)
            x = base.copy()
            x[0] += shift
            us = []
            for k in range(5):
                u, _ = c.step(0.0025 * k, x)
                us.append(u)
            commands.append(np.array(us))
        for cmd in commands[1:]:
            np.testing.assert_allclose(cmd, commands[0], atol=1e-9)
        # The wrapped reading of the same physical state (q1 = -pi - 0.02 + 2 pi) as well.
        c = RtiController(P, X, U, 0.02, cfg)
        u_wrapped, _ = c.step(0.0, np.array([-np.pi - 0.02 + 2 * np.pi, 0.03, 0.1, -0.2]))
        np.testing.assert_allclose(u_wrapped, commands[0][0], atol=1e-9)
        # And -pi + 0.02 (just across the cut) is the mirror state, not a 2 pi error.
        c = RtiController(P, X, U, 0.02, cfg)
        u_cut, info = c.step(0.0, np.array([-np.pi + 0.02, 0.0, 0.0, 0.0]))
        assert info.status == Status.OK
        assert np.abs(u_cut).max() < cfg.main_torque_limit_nm + 1e-12


@pytest.mark.unit
def test_nan_state_gives_zero_command_and_status():
    X, U = _upright_reference()
    c = RtiController(P, X, U, 0.02, load_config("pendubot"))
    u, info = c.step(0.0, np.array([np.nan, 0, 0, 0]))
    assert np.array_equal(u, np.zeros(2)) and info.status == Status.NAN_STATE
    assert c.failures == 1


@pytest.mark.unit
def test_ill_posed_qp_from_a_diverged_iterate_is_a_failed_update_not_a_crash():
    """A diverged iterate (seen once in a benchmark trial) gave velocity-row bounds of -2.6e21,
    which the QP solver rejects with an exception: the update reports a failed QP with a zero
    command, and the next preparation is well posed again."""

    X, U = _upright_reference()
    rti = RtiController(P, X, U, 0.02, load_config("acrobot", "compliant"))
    x = np.array([np.pi, 0.01, 0.0, 0.0])
    for k in range(3):
        u, info = rti.step(0.0025 * k, x)
        assert info.status == Status.OK
    rti._Vs[...] = 1e22                        # prepared velocity rows of a diverged iterate
    with pytest.raises(RuntimeError, match="Ill-posed"):
        rti._qp_fn(h=np.eye(rti._qp_fn.size1_in(0)), lba=-1e20, uba=-2.6e21,
                   a=np.zeros(rti._qp_fn.sparsity_in(2).shape), g=0.0, lbx=-1, ubx=1)
    u, info = rti.feedback(0.0075, x)
    assert info.status == Status.QP_FAILED and np.all(u == 0.0) and rti.failures == 1
    rti.prepare()
    u, info = rti.step(0.01, x)
    assert info.status == Status.OK and np.abs(u).max() > 0.0


@pytest.mark.unit
def test_from_files_refuses_reference_of_other_parameters(tmp_path):
    other = P.scaled(P1=1.01)
    path = dp_model.save_params(tmp_path / "other.yaml", other)
    with pytest.raises(ReferenceFileError, match="sha256"):
        RtiController.from_files(path, shipped_reference_path("pendubot", "compliant"),
                                 "pendubot", "compliant")


@pytest.mark.unit
def test_config_rejects_unknown_fields(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("nmpc:\n  horizon: 18\n  Qx: [1, 2]\n")
    with pytest.raises(ValueError, match="Qx"):
        load_config("pendubot", path=bad)


def _cell204_model() -> dp_model.BaseParams:
    """The benchmark's cell 204 (inertias x 0.9, gravity x 1.1, friction x 2): stiff near rest."""
    from dp_bringup.benchmark import cell_params, load_cells

    return cell_params(204, load_cells()[204])


@pytest.mark.closed_loop
def test_step_counts_follow_the_model_stiffness_and_keep_the_hold_alive(monkeypatch):
    """On the cell-204 model (fastest mode 1194 1/s at eps 0.1) the configured 8 RK4 steps per
    node and one 5-ms latency step are unstable near rest: node sensitivities of 1e17 froze the
    command while the acrobot fell (benchmark, hold lost 2 s after every swing-up).  With the
    step counts from ``stable_rk4_substeps`` the sensitivities stay physical and the acrobot
    holds upright through a 2-period command delay on that plant."""
    from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
    from dp_nmpc import rti as rti_mod

    p204 = _cell204_model()
    X, U = _upright_reference()
    cfg = load_config("acrobot", "compliant", latency_compensation_s=0.005)
    x_rest = np.array([np.pi, 0.0, 0.0, 0.0])

    def node_sensitivity(ctrl: RtiController) -> float:
        for k in range(4):
            ctrl.step(0.0025 * k, x_rest)
        return float(np.abs(ctrl._Phi).max())

    rti = RtiController(p204, X, U, 0.02, cfg)
    assert (rti.node_substeps, rti.latency_substeps) == (10, 3)
    assert node_sensitivity(rti) < 1e4
    with monkeypatch.context() as m:               # the fixed counts the NMPC had before
        m.setattr(rti_mod, "stable_rk4_substeps", lambda d, p, e=0.05, minimum=1, **kw: max(minimum, 1))
        old = RtiController(p204, X, U, 0.02, cfg)
        assert old.node_substeps == 8 and node_sensitivity(old) > 1e10

    plant = SimPlant(SimPlantConfig(robot="acrobot", initial_state=[np.pi + 0.005, -0.005, 0.0, 0.0],
                                    command_latency_steps=2, measurement_latency_steps=0, seed=3),
                     p204)
    rti.reset()
    commands = []
    for _ in range(int(4.0 / 0.0025)):
        s = plant.measure()
        u, info = rti.step(s.t, np.concatenate([s.q, s.dq]))
        assert info.status == Status.OK
        commands.append(u[1])
        plant.step(u)
    assert plant.exception is None and u[0] == 0.0
    assert abs(_wrap(plant.x[0] - np.pi)) < 0.05 and abs(_wrap(plant.x[1])) < 0.05, plant.x
    assert np.std(commands[-400:]) > 0.0                  # a live feedback, not a frozen command


def _fd_node_map(p: dp_model.BaseParams, x: np.ndarray, u: np.ndarray, dt: float, sub: int,
                 h: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of ``sub`` RK4 steps by central differences of dp_model.rk4_step (numeric)."""
    def f(xx, uu):
        for _ in range(sub):
            xx = np.asarray(dp_model.rk4_step(xx, uu, dt / sub, p), dtype=float).ravel()
        return xx
    A = np.column_stack([(f(x + h * e, u) - f(x - h * e, u)) / (2 * h) for e in np.eye(4)])
    B = np.column_stack([(f(x, u + h * e) - f(x, u - h * e)) / (2 * h) for e in np.eye(2)])
    return A, B


@pytest.mark.unit
def test_tracking_lqr_cost_to_go_equals_the_batch_optimum_and_the_upright_fixed_point():
    """The time-varying Riccati recursion's x0' P_0 x0 is the optimal cost of the finite-horizon
    LQR solved as one least-squares problem on finite-difference linearisations; on a reference
    resting upright every node keeps the upright DARE solution."""
    from dp_nmpc.terminal import tracking_lqr_costs, upright_lqr_cost
    from dp_reference.reference_file import load_shipped_reference

    Q, R, dt, sub, active = np.array([120.0, 50.0, 2.0, 2.0]), np.array([0.05]), 0.02, 8, [1]
    Pu = upright_lqr_cost(P, active, Q, R, dt, sub)
    Xu, Uu = _upright_reference(12)
    Ps = tracking_lqr_costs(P, active, Q, R, dt, sub, Xu, Uu, Pu, 11)
    assert np.allclose(Ps, Pu, rtol=1e-6, atol=1e-6 * np.abs(Pu).max())

    ref = load_shipped_reference("acrobot", "compliant", P)
    k0, end = 40, 52                                    # a fast part of the swing-up, 12 nodes
    X, U = ref.X[:, k0:end + 1], ref.U[:, k0:end]
    Ps = tracking_lqr_costs(P, active, Q, R, dt, sub, X, U, Pu, end - k0)
    assert np.allclose(Ps[-1], Pu)
    pc = P.scaled(cf1=0.0, cf2=0.0)                     # the recursion's model has no Coulomb term
    lin = [_fd_node_map(pc, X[:, k], U[:, k], dt, sub) for k in range(end - k0)]
    n = end - k0
    x0 = np.array([0.05, -0.1, 0.5, -1.0])
    # x_k = Phi_k x0 + sum_j G_kj u_j; minimise sum_k<n x'Qx + u'Ru + x_n' Pu x_n
    Phi, G = [np.eye(4)], [np.zeros((4, n))]
    for k, (A, B) in enumerate(lin):
        g = A @ G[-1]
        g[:, k] += B[:, active[0]]
        Phi.append(A @ Phi[-1])
        G.append(g)
    H = np.diag(np.full(n, R[0])) + sum(G[k].T @ np.diag(Q) @ G[k] for k in range(n)) + G[n].T @ Pu @ G[n]
    c = sum(G[k].T @ np.diag(Q) @ Phi[k] @ x0 for k in range(n)) + G[n].T @ Pu @ Phi[n] @ x0
    u = -np.linalg.solve(H, c)
    xs = [Phi[k] @ x0 + G[k] @ u for k in range(n + 1)]
    batch = sum(xs[k] @ np.diag(Q) @ xs[k] for k in range(n)) + R[0] * u @ u + xs[n] @ Pu @ xs[n]
    assert x0 @ Ps[0] @ x0 == pytest.approx(batch, rel=1e-4)
    assert not np.allclose(Ps[0], Pu, rtol=0.5)         # the swing's cost-to-go is not the hold's


@pytest.mark.unit
def test_tvlqr_terminal_weight_follows_the_horizon_end():
    """terminal_cost_hold 'tvlqr': each window's terminal weight is the cost-to-go at the node
    where the horizon ends (the upright LQR's once it ends in the hold); reading a window leaves
    the prepared weights as they were."""
    from dp_nmpc.terminal import tracking_lqr_costs, upright_lqr_cost
    from dp_reference.reference_file import load_shipped_reference

    ref = load_shipped_reference("acrobot", "compliant", P)
    cfg = load_config("acrobot", "compliant", terminal_cost_hold="tvlqr", codegen=False)
    c = RtiController(P, ref.X, ref.U, ref.dt, cfg)
    R = np.asarray(cfg.R)[c.active]
    Pu = upright_lqr_cost(P, c.active, np.asarray(cfg.Q), R, ref.dt, c.node_substeps)
    Ps = tracking_lqr_costs(P, c.active, np.asarray(cfg.Q), R, ref.dt, c.node_substeps, ref.X, ref.U,
                            Pu, c.hold_start)
    before = c._weights.copy()
    for node in (0, 37, c.hold_start - c.N - 1):
        _, _, W = c.horizon_reference(node * ref.dt)
        assert np.allclose(W, Ps[node + c.N])
    _, _, W = c.horizon_reference(10.25 * ref.dt)                 # between nodes: interpolated
    assert np.allclose(W, 0.75 * Ps[10 + c.N] + 0.25 * Ps[11 + c.N])
    _, _, W = c.horizon_reference(c.hold_start * ref.dt)
    assert np.allclose(W, Pu)
    assert np.array_equal(c._weights, before)


@pytest.mark.unit
def test_in_a_stall_burst_the_command_is_the_plan_averaged_over_a_held_torque():
    """Decision 0056.  Side by side with the hedge off, on the same states along the pendubot's
    swing-up: the same command until a sample step longer than ``stall_gap_s``; then, for
    ``stall_burst_s``, the plan's torques weighted as a torque held ``stall_hedge_s`` moves the
    position (the integral of 2 (H - s) over each node, here by quadrature); then the first again."""
    from dataclasses import replace

    from dp_reference.reference_file import load_shipped_reference

    ref = load_shipped_reference("pendubot", "compliant")
    cfg = load_config("pendubot")
    on = RtiController(P, ref.X, ref.U, ref.dt, cfg)
    off = RtiController(P, ref.X, ref.U, ref.dt, replace(cfg, stall_hedge_s=0.0))
    H, dt = cfg.stall_hedge_s, ref.dt
    s = np.linspace(0.0, H, 30001)
    w = np.array([np.trapezoid(np.where((s >= k * dt) & (s <= (k + 1) * dt), 2 * (H - s), 0.0), s)
                  for k in range(2)])
    w /= w.sum()
    assert dt < H < 2 * dt and abs(w[0] - 8 / 9) < 1e-3        # 30 ms over 20-ms nodes
    slew = cfg.slew_rate_nm_s[0] * cfg.control_period_s
    j = 0                                                     # pendubot: shoulder driven
    ts = list(np.arange(0, 100) * 0.0025)                     # regular steps ...
    ts += [ts[-1] + cfg.stall_gap_s - 1e-9]                   # ... one as long as the gap: no stall
    ts += [ts[-1] + 0.05]                                     # a 50-ms stall
    ts += list(ts[-1] + np.arange(1, 200) * 0.0025)           # 0.5 s of regular steps
    i_stall, prev = 101, 0.0
    for i, t in enumerate(ts):
        x = ref.X[:, min(int(t / dt), ref.X.shape[1] - 1)]
        u_on, _ = on.feedback(t, x)
        u_off, _ = off.feedback(t, x)
        if i < i_stall:
            np.testing.assert_array_equal(u_on, u_off)
            assert on.stall_hedged_updates == 0
        plan = on.planned_torques()
        if i == i_stall:
            avg = float(plan[0, :2] @ w)
            expect = min(max(avg, prev - slew, -cfg.main_torque_limit_nm),
                         min(prev + slew, cfg.main_torque_limit_nm))
            assert abs(u_on[j] - expect) < 1e-7 and abs(u_on[j] - plan[0, 0]) > 1e-5   # quadrature
            np.testing.assert_allclose(off.planned_torques()[0, 0], u_off[j], atol=1e-12)
        if t > ts[i_stall] + cfg.stall_burst_s + 1e-9:
            assert abs(u_on[j] - plan[0, 0]) < 1e-12               # the burst is over
        prev = float(u_on[j])
        on.prepare()
        off.prepare()
    n = int(round(cfg.stall_burst_s / 0.0025)) + 1
    assert on.stall_hedged_updates == n
    on.reset()                                    # a new swing-up from its clock's start, as in a test:
    on.feedback(ts[i_stall] + 0.1, ref.X[:, 0])   # inside the burst: hedged (it is the platform's) ...
    on.reset()
    on.feedback(0.0, ref.X[:, 0])                 # ... before its first stall: not
    assert on.stall_hedged_updates == n + 1


@pytest.mark.unit
def test_controllers_of_one_structure_share_the_compiled_functions_not_the_buffers():
    """A second controller of the same structure (another model: the rebuild after an
    identification) reuses the compiled functions (decision 0060), but runs on its own buffers:
    interleaved with the first, each gives the commands it gives alone."""
    from dp_reference.reference_file import load_shipped_reference

    ref = load_shipped_reference("pendubot", "compliant", P)
    cfg = load_config("pendubot")
    other = P.scaled(P1=1.02, P4=0.97)
    a, b = RtiController(P, ref.X, ref.U, ref.dt, cfg), RtiController(other, ref.X, ref.U, ref.dt, cfg)
    assert a._prep.fn is b._prep.fn and a._fb.fn is b._fb.fn
    assert b.node_substeps == a.node_substeps
    states = [ref.X[:, k] + 0.01 * np.array([1.0, -1.0, 5.0, -5.0]) for k in range(0, 60, 3)]

    def alone(params):
        c = RtiController(params, ref.X, ref.U, ref.dt, cfg)
        out = []
        for k, x in enumerate(states):
            out.append(c.feedback(k * 0.0025, x)[0].copy())
            c.prepare()
        return np.array(out)

    together_a, together_b = [], []
    for k, x in enumerate(states):
        together_a.append(a.feedback(k * 0.0025, x)[0].copy())
        together_b.append(b.feedback(k * 0.0025, x)[0].copy())
        a.prepare()
        b.prepare()
    np.testing.assert_array_equal(np.array(together_a), alone(P))
    np.testing.assert_array_equal(np.array(together_b), alone(other))
    assert np.abs(np.array(together_a) - np.array(together_b)).max() > 1e-6   # the models differ
