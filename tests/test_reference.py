"""Shipped swing-up references: dynamics, bounds, provenance, loader refusals, CLI, one OCP solve."""

from __future__ import annotations

import math
import shutil

import numpy as np
import pytest

from dp_model import ROBOTS, load_shipped, shipped_params_path
from dp_reference import (
    Reference,
    ReferenceFileError,
    load_reference,
    shipped_reference_path,
)

COMBOS = [(r, m) for r in ("acrobot", "pendubot") for m in ("compliant", "assisted")]
X_STAR = np.array([math.pi, 0.0, 0.0, 0.0])
EPS, V0 = 0.05, 0.5


# ----------------------------------------------------------- independent model (spec equations)

def _xdot(x: np.ndarray, tau: np.ndarray, p: dict[str, float]) -> np.ndarray:
    q1, q2, dq1, dq2 = x
    c2, s2 = math.cos(q2), math.sin(q2)
    m11 = p["P1"] + 2 * p["P2"] * c2
    m12 = p["P3"] + p["P2"] * c2
    m22 = p["P6"]
    h = np.array([-p["P2"] * s2 * (2 * dq1 * dq2 + dq2**2), p["P2"] * s2 * dq1**2])
    s12 = math.sin(q1 + q2)
    g = np.array([p["P4"] * math.sin(q1) + p["P5"] * s12, p["P5"] * s12])
    dq = np.array([dq1, dq2])
    b = np.array([p["b1"], p["b2"]])
    cf = np.array([p["cf1"], p["cf2"]])
    d = np.array([p["d1"], p["d2"]])
    fr = b * dq + cf * np.tanh(dq / EPS) + d * dq * np.sqrt(dq**2 + V0**2)
    ddq = np.linalg.solve(np.array([[m11, m12], [m12, m22]]), tau - h - g - fr)
    return np.array([dq1, dq2, ddq[0], ddq[1]])


def _rk4(x: np.ndarray, tau: np.ndarray, dt: float, p: dict[str, float], substeps: int = 1) -> np.ndarray:
    h = dt / substeps
    for _ in range(substeps):
        k1 = _xdot(x, tau, p)
        k2 = _xdot(x + h / 2 * k1, tau, p)
        k3 = _xdot(x + h / 2 * k2, tau, p)
        k4 = _xdot(x + h * k3, tau, p)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


@pytest.fixture(scope="module")
def params():
    return load_shipped("cell203")


@pytest.fixture(scope="module", params=COMBOS, ids=[f"{r}-{m}" for r, m in COMBOS])
def shipped(request, params) -> Reference:
    robot, mode = request.param
    return load_reference(shipped_reference_path(robot, mode), params=params, robot=robot, mode=mode)


# ----------------------------------------------------------- shipped references

@pytest.mark.unit
def test_shipped_is_dynamically_consistent(shipped: Reference, params) -> None:
    """Re-simulate every node interval of the swing-up from X0 = 0 with the independent RK4."""
    p = params.values()
    N = shipped.swing_up_nodes
    sub = int(shipped.meta["rk4_substeps"])
    assert np.array_equal(shipped.X[:, 0], np.zeros(4))
    err = np.array([np.abs(_rk4(shipped.X[:, k], shipped.U[:, k], shipped.dt, p, sub)
                           - shipped.X[:, k + 1]).max() for k in range(N)])
    assert err.max() < 1e-6, f"node {err.argmax()} differs by {err.max():.3g}"
    assert np.abs(shipped.X[:, N] - X_STAR).max() < 1e-6
    # One open-loop rollout of U from X0 (possible because the 8-substep step is stable at
    # the stiff friction kink; with the spec's single step it drifts off by 0.05-0.5 rad).
    x = np.zeros(4)
    drift = 0.0
    for k in range(N):
        x = _rk4(x, shipped.U[:, k], shipped.dt, p, sub)
        drift = max(drift, float(np.abs(x - shipped.X[:, k + 1]).max()))
    assert drift < 1e-6, f"open-loop re-simulation from X0 drifts by {drift:.3g}"


@pytest.mark.unit
def test_shipped_hold_bounds_and_provenance(shipped: Reference, params) -> None:
    m = shipped.meta
    N = shipped.swing_up_nodes
    assert shipped.dt == pytest.approx(0.02)
    assert m["T"] == pytest.approx(N * shipped.dt) and 3.0 <= m["T"] <= 6.0
    assert m["ipopt_success"] is True
    assert m["ipopt_status"] in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    assert m["params_sha256"] == params.sha256() == shipped.params_sha256
    assert m["params_file"] == shipped_params_path().name
    assert shipped.nodes == N + int(round(m["hold_s"] / shipped.dt)) + 1
    # hold: exactly upright, zero torque; upright at rest is an equilibrium of the model
    assert np.array_equal(shipped.X[:, N + 1:], np.repeat(X_STAR[:, None], shipped.nodes - N - 1, axis=1))
    assert np.array_equal(shipped.U[:, N:], np.zeros((2, shipped.nodes - 1 - N)))
    assert np.abs(_rk4(X_STAR, np.zeros(2), shipped.dt, params.values()) - X_STAR).max() < 1e-12
    # bounds
    bounds = np.array([0.0, 0.0])
    r = ROBOTS[shipped.robot]
    bounds[r.active] = 0.13
    bounds[r.passive] = 0.0 if shipped.mode == "compliant" else 0.005
    assert m["torque_bounds_nm"] == pytest.approx(bounds.tolist())
    assert np.all(np.abs(shipped.U) <= bounds[:, None] + 1e-9)
    assert np.abs(shipped.X[2:]).max() <= 20.0 + 1e-6
    assert m["peak_abs_dq_rad_s"] == pytest.approx(np.abs(shipped.X[2:]).max())
    assert m["tau2_integral"] == pytest.approx((shipped.U**2).sum() * shipped.dt)
    if shipped.mode == "compliant":
        assert np.all(shipped.U[r.passive] == 0.0)            # identically zero, not just small
    assert m["R_ref"] == ([5.0, 1.0] if shipped.robot == "acrobot" else [1.0, 1.0])
    assert m["terminal_weight"] == 50.0


# ----------------------------------------------------------- loader

@pytest.mark.unit
def test_loader_refuses_other_parameters(params, tmp_path) -> None:
    path = shipped_reference_path("acrobot", "compliant")
    with pytest.raises(ReferenceFileError, match=r"params_sha256.*does not match"):
        load_reference(path, params=params.scaled(P1=1.01))
    ref = load_reference(path)
    ref.params_sha256 = "0" * 64
    bad = ref.save(tmp_path / "other.npz")
    with pytest.raises(ReferenceFileError, match=r"other\.npz.*params_sha256") as e:
        load_reference(bad, params=params)
    assert isinstance(e.value, ValueError)


@pytest.mark.unit
def test_loader_refuses_robot_mode_shape_and_nonfinite(params, tmp_path) -> None:
    path = shipped_reference_path("pendubot", "compliant")
    with pytest.raises(ReferenceFileError, match="field 'robot'"):
        load_reference(path, robot="acrobot")
    with pytest.raises(ReferenceFileError, match="field 'mode'"):
        load_reference(path, mode="assisted")
    ref = load_reference(path)
    np.savez(tmp_path / "shape.npz", X=ref.X.T, U=ref.U, dt=ref.dt, robot=ref.robot, mode=ref.mode,
             params_sha256=ref.params_sha256)
    with pytest.raises(ReferenceFileError, match=r"shape\.npz: field 'X'"):
        load_reference(tmp_path / "shape.npz")
    X = ref.X.copy()
    X[1, 7] = np.nan
    np.savez(tmp_path / "nan.npz", X=X, U=ref.U, dt=ref.dt, robot=ref.robot, mode=ref.mode,
             params_sha256=ref.params_sha256)
    with pytest.raises(ReferenceFileError, match="non-finite"):
        load_reference(tmp_path / "nan.npz")
    U = ref.U.copy()
    U[1, 3] = 1e-4                                    # passive torque in a compliant reference
    np.savez(tmp_path / "passive.npz", X=ref.X, U=U, dt=ref.dt, robot=ref.robot, mode=ref.mode,
             params_sha256=ref.params_sha256)
    with pytest.raises(ReferenceFileError, match="passive"):
        load_reference(tmp_path / "passive.npz")
    with pytest.raises(ReferenceFileError, match="not found"):
        load_reference(tmp_path / "missing.npz")


@pytest.mark.unit
def test_save_load_round_trip(tmp_path) -> None:
    src = shipped_reference_path("acrobot", "assisted")
    shutil.copy(src, tmp_path / "a.npz")
    ref = load_reference(tmp_path / "a.npz")
    again = load_reference(ref.save(tmp_path / "b.npz"))
    assert np.array_equal(again.X, ref.X) and np.array_equal(again.U, ref.U)
    assert again.meta == ref.meta and again.dt == ref.dt


# ----------------------------------------------------------- CLI and one short solve

@pytest.mark.closed_loop
def test_cli_show_and_plot(tmp_path, capsys) -> None:
    from dp_reference.cli import main

    path = shipped_reference_path("pendubot", "compliant")
    assert main(["show", str(path), "--params", str(shipped_params_path())]) == 0
    out = capsys.readouterr().out
    assert "pendubot / compliant" in out and "peak |dq|" in out
    assert main(["plot", str(path), "-o", str(tmp_path / "fig.png")]) == 0
    assert (tmp_path / "fig.png").stat().st_size > 10_000
    assert main(["show", str(tmp_path / "nope.npz")]) == 2


@pytest.mark.closed_loop
def test_short_ocp_solve_converges_with_passive_torque_fixed(params) -> None:
    """One short IPOPT solve of the OCP machinery: 0.4 s from hanging, terminal constraints
    relaxed to the terminal cost; converges, dynamics consistent, passive torque exactly 0."""
    from dp_reference.ocp import SwingUpOcp, load_ocp_config

    n = 20
    ocp = SwingUpOcp(params, "pendubot", "compliant", n, load_ocp_config(), print_level=0,
                     max_iter=200)
    sol = ocp.solve(np.zeros((4, n + 1)), np.zeros((2, n)), hard_terminal=False)
    assert sol.status == "Solve_Succeeded", sol.status   # (terminal error is a cost here)
    assert sol.max_defect < 1e-8
    assert np.all(sol.U[1] == 0.0)
    assert np.abs(sol.U[0]).max() <= 0.13 + 1e-9
    assert np.abs(sol.X[:, -1] - np.array([np.pi, 0, 0, 0])).max() < np.abs(
        np.array([np.pi, 0, 0, 0])).max()  # the terminal cost pulled it towards upright
