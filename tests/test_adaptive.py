"""Online identification (dp_sysid.online), re-planning (dp_reference.rescale) and the adaptive
controller (dp_nmpc.adaptive, dp_nmpc.commissioning).

- The similarity transform is exact: a model with inertias x a and gravity terms x g (no
  friction) follows the time-scaled, torque-scaled reference (checked by an independent RK4
  rollout of dp_model).
- ``identify`` on 8 s of closed-loop data from a cell-202 plant (the shipped cell-203 controller
  failing its swing-ups) recovers P1..P6 within 3 % and the cell's 2-update command delay.
- On data of the plant it already models, ``commission`` finds no inertia or gravity term off by
  3 % and keeps the model (no re-planning).
- Closed loop: on the simulated cell-202 pendubot the adaptive controller adopts an identified
  model after its lost swing-ups and then swings up and holds, passive torque exactly 0.
- Candidates: after ``switch_after_failures`` lost swing-ups in a row the controller swings up
  with the best other (model, reference) by its success record, announces the model (for the
  estimator) and counts the outcome for the candidate that swung up.
- Bad settings name the file and the field.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np
import pytest

import dp_model
from dp_bringup.benchmark import cell_params, load_cells, uptime_s
from dp_bringup.closed_loop import run_closed_loop
from dp_estimator import EstimatorConfig, VelocityEstimator
from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig
from dp_nmpc.adaptive import AdaptiveController
from dp_nmpc.candidates import Candidate
from dp_nmpc.commissioning import AdaptationConfig, commission, load_adaptation_config
from dp_nmpc.config import load_config
from dp_nmpc.factory import build_controller
from dp_reference.reference_file import load_shipped_reference
from dp_reference.rescale import scaled_reference, similarity_scales
from dp_sysid.online import identify

pytestmark = pytest.mark.closed_loop

P203 = dp_model.load_shipped()
NMPC_PENDUBOT = load_config("pendubot", "compliant")


@functools.cache
def _cell(c: int) -> tuple[dp_model.BaseParams, dict]:
    spec = load_cells()[c]
    return cell_params(c, spec), dict(spec.get("plant") or {})


def _closed_loop_log(robot: str, cell: int, duration_s: float, seed: int = 3):
    params, plant_cfg = _cell(cell)
    plant = SimPlant(SimPlantConfig(robot=robot, seed=seed, **plant_cfg), params)
    ctrl = build_controller(robot, params=P203, startup=False)
    # The model-based Kalman estimate (filtered with the controller's model): a log whose fit
    # explains it better than the plant's own model, the premise of the commissioning tests.
    est = VelocityEstimator(EstimatorConfig(method="kalman"))
    return run_closed_loop(plant, ctrl, duration_s, est), ctrl


def test_similarity_transform_is_exact_without_friction():
    a, g = 1.1, 0.9
    p0 = P203.scaled(b1=0.0, b2=0.0, cf1=0.0, cf2=0.0, d1=0.0, d2=0.0)
    p1 = p0.scaled(P1=a, P2=a, P3=a, P6=a, P4=g, P5=g)
    sigma, gs = similarity_scales(p1, p0)
    assert sigma == pytest.approx(math.sqrt(a / g)) and gs == pytest.approx(g)
    # An open-loop swing of p0 under a smooth torque, on a fine grid.
    dt, n = 0.002, 400
    U0 = np.zeros((2, n))
    U0[0] = 0.05 * np.sin(np.arange(n) * dt * 6.0)
    X0 = dp_model.rollout(np.zeros(4), U0.T, dt, p0, substeps=4).T
    Xs, Us = scaled_reference(X0, U0, n, dt, sigma, gs)
    # Xs is X0 at t / sigma (interpolated on the same grid): p1 under Us must reproduce it.
    X1 = dp_model.rollout(Xs[:, 0], Us.T, dt, p1, substeps=4).T
    m = Us.shape[1]
    assert m == round(n * sigma)
    err = np.abs(X1[:, :m] - Xs[:, :m]).max(axis=1)
    assert err[:2].max() < 2e-3 and err[2:].max() < 2e-2, err
    # ... and p0 under the same torques does not (the check can fail).
    X_wrong = dp_model.rollout(Xs[:, 0], Us.T, dt, p0, substeps=4).T
    assert np.abs(X_wrong[:2, :m] - Xs[:2, :m]).max() > 0.05


def test_identify_closed_loop_data_of_another_cell():
    log, ctrl = _closed_loop_log("pendubot", 202, 8.0)
    assert any(tr["to"] == "BRAKE" for tr in ctrl.transitions)          # the 203 model fails there
    cfg = AdaptationConfig(enabled=True)
    ident = identify(log.t, log.x_est, log.u, P203, cfg)
    assert ident is not None and ident.windows >= 10
    true, _ = _cell(202)
    got, want = ident.params.values(), true.values()
    # Free anchors and 3 RK4 substeps per update: largest error 0.13 % on this log; the spec's
    # anchored windows with one RK4 step per update gave 0.66 % (P2).
    for name in ("P1", "P2", "P3", "P4", "P5", "P6"):
        assert got[name] == pytest.approx(want[name], rel=0.005), name
    assert ident.latency_steps == 2                                    # cells.yaml: 202 commands 2 late
    assert ident.cost < 0.01 * ident.cost_current


def test_identify_the_acrobot_on_cell_202_from_its_first_seconds():
    """The first identification of benchmark trial acrobot_202_1 (its plant seed, 4.1 s of
    closed-loop state estimates). Started from the cell-203 model, the free-anchor fit at the
    true delay fell into a local minimum (cost 8.3 against 0.23 at a wrong delay, which won with
    1.7 % errors); identify starts it from the anchored fit."""
    log, _ = _closed_loop_log("acrobot", 202, 4.1, seed=1349424585)
    ident = identify(log.t, log.x_est, log.u, P203, AdaptationConfig(enabled=True))
    assert ident is not None and ident.windows >= 8
    assert ident.latency_steps == 2                                    # cells.yaml: 202 commands 2 late
    true, _ = _cell(202)
    got, want = ident.params.values(), true.values()
    for name in ("P1", "P2", "P3", "P4", "P5", "P6"):
        assert got[name] == pytest.approx(want[name], rel=0.005), name


def test_commission_keeps_a_model_that_already_fits():
    log, _ = _closed_loop_log("pendubot", 203, 8.0)
    ref = load_shipped_reference("pendubot", params=P203)
    res = commission(log.t, log.x_est, log.u, P203, "pendubot", "compliant", ref.X, ref.U,
                     ref.swing_up_nodes, ref.dt, P203, AdaptationConfig(enabled=True), NMPC_PENDUBOT)
    out = res.record
    assert out["identified"] and out["adopt"] is False and not res.adopt
    assert out["max_inertia_gravity_change"] < 0.03
    assert not res.candidates and "not clearly different" in out["reason"]


def test_commission_while_failing_adopts_a_better_fit_with_gravity_candidates():
    """A failing controller takes any fit that explains its data better, even one within 3 % of
    its model, and gets one reference per gravity factor (P4, P5 scaled, the rest identical)."""
    log, _ = _closed_loop_log("pendubot", 203, 8.0)
    ref = load_shipped_reference("pendubot", params=P203)
    cfg = AdaptationConfig(enabled=True, gravity_factors=(1.0, 1.03, 0.97))
    res = commission(log.t, log.x_est, log.u, P203, "pendubot", "compliant", ref.X, ref.U,
                     ref.swing_up_nodes, ref.dt, P203, cfg, NMPC_PENDUBOT, failing=True)
    out = res.record
    assert out["identified"] and out["failing"] and out["adopt"] is True and res.adopt
    assert out["cost"] < out["cost_current"] and out["max_inertia_gravity_change"] < 0.03
    first, *alts = res.candidates
    assert first.gravity_factor == 1.0 and first.params == res.params
    assert [a.gravity_factor for a in alts] == [1.03, 0.97]
    for a in alts:
        for name, v in a.params.items():
            k = a.gravity_factor if name in ("P4", "P5") else 1.0
            assert v == pytest.approx(res.params[name] * k, rel=1e-12)
        assert a.X.shape[0] == 4 and a.U.shape[1] == a.X.shape[1] - 1
    assert first.X.shape[0] == 4 and res.compute_s == pytest.approx(3.5 + 3 * 1.1)


def test_adaptive_pendubot_swings_up_on_cell_202():
    params, plant_cfg = _cell(202)
    plant = SimPlant(SimPlantConfig(robot="pendubot", seed=0, **plant_cfg), params)
    ctrl = build_controller("pendubot", params=P203, adaptation=True, startup=False)
    assert isinstance(ctrl, AdaptiveController)
    log = run_closed_loop(plant, ctrl, 30.0, VelocityEstimator(EstimatorConfig()))
    assert log.exception is None
    assert np.all(log.u[:, 1] == 0.0)
    done = [a for a in ctrl.adaptations if a.get("state") == "done"]
    assert done and done[0]["adopted"] and done[0]["t_ready"] >= done[0]["t_launch"] + done[0]["compute_s"]
    t_adopt = done[0]["t_ready"]
    assert uptime_s(log.t, log.q_meas, 0.0025) > 10.0
    up = log.t[(np.abs((log.q_meas[:, 0] - math.pi + math.pi) % (2 * math.pi) - math.pi) < 0.2)
               & (np.abs(log.q_meas[:, 1]) < 0.2)]
    assert up.size and up[0] > t_adopt                       # upright only with the identified model
    e1, e2 = log.final_error()
    assert e1 < 0.05 and e2 < 0.05
    # Without adaptation the same plant is never upright.
    plant = SimPlant(SimPlantConfig(robot="pendubot", seed=0, **plant_cfg), params)
    base = build_controller("pendubot", params=P203, startup=False)
    log0 = run_closed_loop(plant, base, 15.0, VelocityEstimator(EstimatorConfig()))
    assert uptime_s(log0.t, log0.q_meas, 0.0025) < 1.0


def test_candidate_switch_after_lost_swing_ups():
    ctrl = build_controller("pendubot", params=P203, adaptation={"switch_after_failures": 3},
                            startup=False)
    base = ctrl.rti
    other = P203.scaled(P4=1.05, P5=1.05)
    ctrl.candidates.append(Candidate("other", other, base.X_ref, base.U_ref,
                                     {"latency_compensation_s": 0.005}))
    period = base.config.control_period_s
    rest = np.zeros(4)
    far = np.array([1.5, 0.0, 0.0, 0.0])        # 1.5 rad from the reference's start: tracking lost
    t = 0.0
    switch = None

    def run(x: np.ndarray, n: int) -> None:
        nonlocal t, switch
        for _ in range(n):
            _, d = ctrl.step(t, x)
            if d.adaptation is not None:
                switch = d.adaptation
                assert d.adopted_params == switch["params"]
            t += period

    run(rest, 1)
    assert ctrl.mode == "SWING_UP"
    for k in range(3):
        run(far, 1)                              # lost -> BRAKE
        assert ctrl.mode == "BRAKE" and ctrl.candidates[0].streak == k + 1
        if k < 2:
            run(rest, 60)                        # settled -> SWING_UP with the same candidate
            assert ctrl.mode == "SWING_UP" and ctrl.rti is base and switch is None
    run(rest, 1)                                 # the next braking update switches
    assert switch is not None and switch["event"] == "switch" and switch["adopted"] is True
    assert switch["to"] == "other" and switch["from"] == {"label": "shipped", "tries": 3, "successes": 0}
    assert switch["params"] == other.values()     # what /controller/model and the estimator get
    assert ctrl.rti is ctrl.candidates[1].rti and ctrl.rti.params.values() == other.values()
    assert ctrl.rti.config.latency_compensation_s == 0.005
    assert ctrl.switches == [{k: v for k, v in switch.items() if k not in ("adopted", "params")}]
    # The candidate in use is credited with the next swing-up's outcome: track the reference.
    run(rest, 60)
    assert ctrl.mode == "SWING_UP"
    t0 = ctrl.rti.t0
    while ctrl.mode == "SWING_UP" and t - t0 < 4.0:
        run(ctrl.inner.reference_state(t), 1)
    assert ctrl.mode == "HOLD"
    assert (ctrl.candidates[1].tries, ctrl.candidates[1].successes, ctrl.candidates[1].streak) == (1, 1, 0)
    assert (ctrl.candidates[0].tries, ctrl.candidates[0].successes) == (3, 0)


def test_bad_adaptation_settings_name_file_and_field(tmp_path: Path):
    with pytest.raises(ValueError, match="executor"):
        AdaptationConfig(executor="thread")
    with pytest.raises(ValueError, match="min_data_s"):
        AdaptationConfig(min_data_s=math.nan)
    with pytest.raises(ValueError, match="latency_steps"):
        AdaptationConfig(latency_steps=())
    f = tmp_path / "pendubot.yaml"
    f.write_text("adaptation:\n  enabled: true\n  window_steps: 80\n")
    with pytest.raises(ValueError, match=r"pendubot\.yaml: adaptation: .*window_steps"):
        load_adaptation_config("pendubot", str(f))
    assert load_adaptation_config("acrobot").enabled is False          # shipped: off unless asked


@pytest.mark.ros
def test_graph_with_adaptation_on_a_cell_202_plant(tmp_path: Path):
    """dp-bringup sim --adapt: the node graph (in-process, lock-step) on a cell-202 plant; the
    adaptation is published on /controller/mode, recorded, and the run ends upright."""
    import json

    from rosbags.highlevel import AnyReader

    from dp_bringup.bagdata import read_run
    from dp_bringup.cli import run_sim
    from dp_bringup.graph import SimOptions, node_specs

    params, _ = _cell(202)
    plant_file = tmp_path / "cell202.yaml"
    dp_model.save_params(plant_file, params, {"cell": 202})
    opts = SimOptions(robot="pendubot", mode="compliant", duration_s=22.0,
                      plant_params_file=str(plant_file), bag_dir=tmp_path / "bag", in_process=True,
                      lockstep=True, adapt=True, startup=False)
    assert {s.name: s for s in node_specs(opts)}["nmpc"].params["adaptation"] is True
    out = run_sim(opts, tmp_path, report=True, plot=False, wall_timeout_s=300.0, quiet=True)
    report = json.loads(Path(out["report_json"]).read_text())
    run = read_run(out["bag"])
    assert not report.get("supervisor_tripped", False)
    assert len(run.command) > 8000 and np.all(run.command.effort[:, 1] == 0.0)   # passive: exactly 0
    with AnyReader([Path(out["bag"])]) as r:
        cons = [c for c in r.connections if c.topic == "/controller/mode"]
        msgs = [json.loads(r.deserialize(raw, c.msgtype).data) for c, _, raw in r.messages(cons)]
    ad = [m["adaptation"] for m in msgs if "adaptation" in m]
    assert ad and ad[0]["adopted"] and ad[0]["latency_steps"] >= 1
    assert abs(ad[0]["params"]["P3"] / params.P3 - 1.0) < 0.05
    modes = [m["to"] for m in msgs if "to" in m]
    assert "BRAKE" in modes and modes[-1] == "HOLD"
    q = run.joint_states.position[-1]
    assert abs((q[0] - math.pi + math.pi) % (2 * math.pi) - math.pi) < 0.05 and abs(q[1]) < 0.05


def test_process_executor_adopts_in_real_time_order():
    """executor: process (the real-time path): the work runs in a child process; the loop keeps
    running meanwhile and the result is adopted at the first BRAKE update after it is done."""
    from concurrent.futures import Future

    params, plant_cfg = _cell(202)
    plant = SimPlant(SimPlantConfig(robot="pendubot", seed=1, **plant_cfg), params)
    ctrl = build_controller("pendubot", params=P203, adaptation={"executor": "process"},
                            startup=False)
    try:
        run_closed_loop(plant, ctrl, 8.0, VelocityEstimator(EstimatorConfig()))
        assert isinstance(ctrl._work.pending, Future)            # launched, not yet adopted
        assert ctrl.adaptations[0]["state"] == "running"
        ctrl._work.pending.result(timeout=240)
        log = run_closed_loop(plant, ctrl, 12.0, VelocityEstimator(EstimatorConfig()))
    finally:
        ctrl.close()
    rec = ctrl.adaptations[0]
    assert rec["state"] == "done" and rec["adopted"] and rec["t_ready"] >= rec["t_launch"]
    assert log.exception is None and np.all(log.u[:, 1] == 0.0)
    e1, e2 = log.final_error()
    assert e1 < 0.05 and e2 < 0.05


def test_adaptive_controller_compiles_the_fit_before_the_run():
    """The fit's step functions are built when the controller is, not inside the first
    identification (whose CPU time delays the adoption)."""
    from dp_sysid import objective

    objective.step_functions.cache_clear()
    objective.anchor_step_function.cache_clear()
    ctrl = build_controller("acrobot", params=P203, adaptation=True, startup=False)
    assert isinstance(ctrl, AdaptiveController)
    assert objective.step_functions.cache_info().currsize == 1
    assert objective.anchor_step_function.cache_info().currsize == 1


def test_adopted_first_then_the_gravity_alternatives_planned_meanwhile():
    """The controller adopts the first candidate as soon as it is planned; the other gravity
    factors' references follow (plan_alternatives), each with the adopted NMPC settings, and
    equal what commission plans for them in one go."""
    from dp_nmpc.commissioning import plan_alternatives

    log, _ = _closed_loop_log("pendubot", 203, 8.0)
    ref = load_shipped_reference("pendubot", params=P203)
    cfg = AdaptationConfig(enabled=True, gravity_factors=(1.0, 1.03, 0.97))
    first = commission(log.t, log.x_est, log.u, P203, "pendubot", "compliant", ref.X, ref.U,
                       ref.swing_up_nodes, ref.dt, P203, cfg, NMPC_PENDUBOT, failing=True,
                       alternatives=False)
    assert first.adopt and len(first.candidates) == 1 and first.pending_factors == (1.03, 0.97)
    full = commission(log.t, log.x_est, log.u, P203, "pendubot", "compliant", ref.X, ref.U,
                      ref.swing_up_nodes, ref.dt, P203, cfg, NMPC_PENDUBOT, failing=True)
    np.testing.assert_array_equal(first.candidates[0].X, full.candidates[0].X)
    import dataclasses

    nmpc = dataclasses.replace(NMPC_PENDUBOT, **first.nmpc_overrides)
    later = plan_alternatives(first.params, first.pending_factors, first.latency_steps,
                              "pendubot", "compliant", ref.X, ref.U, ref.swing_up_nodes, ref.dt, P203,
                              nmpc, cfg)
    assert later.cpu_s > 0 and later.compute_s == pytest.approx(2 * 1.1)
    for a, b in zip(later.candidates, full.candidates[1:], strict=True):
        assert a.gravity_factor == b.gravity_factor
        np.testing.assert_array_equal(a.X, b.X)
        np.testing.assert_array_equal(a.U, b.U)
