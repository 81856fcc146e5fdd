"""Recovery state machine around the RTI: brake law, transitions, closed-loop recovery.

Closed-loop cases (lock-step, no ROS, shipped cell-203 plant with the shipped sim realism):
reset to hanging at rest, reset to an arbitrary state, push at upright.  Each must end upright
(HOLD, final error < 0.1 rad) without a platform exception, with |u_main| <= 0.13 N m and the
passive command exactly 0.  A 3 rad/s elbow push knocks the acrobot out of the hold; the
counter-pumping brake then settles it hanging and the swing-up runs again.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

import dp_model
from dp_bringup.closed_loop import run_closed_loop
from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig, disturbances_json
from dp_nmpc import Status
from dp_nmpc.factory import build_controller
from dp_nmpc.recovery import (
    BRAKE,
    HOLD,
    SWING_UP,
    RecoveringController,
    RecoveryConfig,
    load_recovery_config,
)

P = dp_model.load_shipped()
ROBOTS = ["pendubot", "acrobot"]


@functools.cache
def _rti(robot: str, **nmpc):
    return build_controller(robot, params=P, recovery=False, nmpc=nmpc)


def _controller(robot: str, nmpc: dict | None = None, **kw) -> RecoveringController:
    """The shipped recovery config of ``robot`` (dp_nmpc/config/<robot>.yaml) + overrides."""
    return RecoveringController(_rti(robot, **(nmpc or {})), robot, load_recovery_config(robot, **kw))


def _wrapped_error(x: np.ndarray) -> tuple[float, float]:
    e1 = abs((x[0] - math.pi + math.pi) % (2 * math.pi) - math.pi)
    e2 = abs((x[1] + math.pi) % (2 * math.pi) - math.pi)
    return e1, e2


@pytest.mark.unit
def test_brake_command_saturates_and_leaves_passive_zero():
    c = _controller("pendubot", brake_gain_nm_s=0.05)
    u = c.brake_command(np.array([1.0, 2.0, 10.0, -30.0]))
    assert u[0] == pytest.approx(-0.13) and u[1] == 0.0
    assert c.brake_command(np.array([0, 0, 1.0, 5.0]))[0] == pytest.approx(-0.05)
    a = _controller("acrobot", brake_gain_nm_s=0.01, counter_pump_amplitude_rad=0.0).brake_command(
        np.array([0, 0, 40.0, -2.0]))
    assert a[0] == 0.0 and a[1] == pytest.approx(0.02)


@pytest.mark.closed_loop
def test_acrobot_counter_pumping_brake_law_and_settling():
    """Elbow PD to q2* = -a (2/pi) atan(dq1 / v); settles hanging faster than plain damping."""
    c = _controller("acrobot")
    k = c.config
    assert k.counter_pump_amplitude_rad > 0          # the shipped acrobot config uses it
    x = np.array([0.3, 0.1, 1.5, -0.4])
    q2_target = -k.counter_pump_amplitude_rad * 2 / math.pi * math.atan(1.5 / k.counter_pump_velocity_rad_s)
    want = -k.counter_pump_kp_nm_rad * (0.1 - q2_target) - k.counter_pump_kd_nm_s * -0.4
    u = c.brake_command(x)
    assert u[0] == 0.0 and u[1] == pytest.approx(min(max(want, -0.13), 0.13), rel=1e-12)
    assert c.brake_command(np.array([0.0, 3.0, 0.0, -200.0]))[1] == pytest.approx(0.13)
    # beyond full_brake_above_rad_s the elbow is opposed with full torque, whatever the PD says
    assert k.full_brake_above_rad_s > 0
    fast = k.full_brake_above_rad_s + 1.0
    assert c.brake_command(np.array([0.0, -3.0, 0.0, fast]))[1] == pytest.approx(-k.torque_limit_nm)
    assert c.brake_command(np.array([0.0, 3.0, 0.0, -fast]))[1] == pytest.approx(k.torque_limit_nm)

    def settle_time(**kw) -> float:
        plant = SimPlant(SimPlantConfig(robot="acrobot", initial_state=[2.0, 0.5, 0.0, 0.0], seed=2))
        ctl = _controller("acrobot", **kw)
        log = run_closed_loop(plant, ctl, 16.0)
        assert log.exception is None and np.all(log.u[:, 0] == 0.0)
        assert np.abs(log.u[:, 1]).max() <= k.torque_limit_nm + 1e-12
        starts = [tr["t"] for tr in ctl.transitions if tr["to"] == SWING_UP and tr["reason"] != "start"]
        return starts[0] if starts else math.inf

    pumped, damped = settle_time(), settle_time(counter_pump_amplitude_rad=0.0)
    assert pumped < 0.7 * damped, (pumped, damped)


@pytest.mark.unit
def test_recovery_config_file_errors(tmp_path):
    bad = tmp_path / "r.yaml"
    bad.write_text("recovery:\n  counter_pump_amplitude_rad: -1.0\n")
    with pytest.raises(ValueError, match=r"r\.yaml: recovery: .*counter_pump_amplitude_rad"):
        load_recovery_config("acrobot", path=str(bad))
    bad.write_text("recovery:\n  brake_gain: 1.0\n")
    with pytest.raises(ValueError, match="unknown field"):
        load_recovery_config("acrobot", path=str(bad))
    with pytest.raises(FileNotFoundError, match="missing.yaml"):
        load_recovery_config("acrobot", path=str(tmp_path / "missing.yaml"))


@pytest.mark.unit
def test_config_validation():
    with pytest.raises(ValueError, match="torque_limit_nm"):
        RecoveryConfig(torque_limit_nm=0.2)
    with pytest.raises(ValueError, match="unknown"):
        RecoveryConfig.from_dict({"nope": 1})
    with pytest.raises(ValueError, match=">= 0"):
        RecoveryConfig(settle_time_s=-1)


@pytest.mark.unit
def test_start_mode_transitions_and_nan_state():
    c = _controller("pendubot")
    u, info = c.step(0.0, np.array([2.0, 1.0, 0.0, 0.0]))     # not hanging: brake first
    assert info.mode == BRAKE and info.mode.code == 2
    assert c.transitions[0]["to"] == BRAKE and info.transitions == (c.transitions[0],)
    u, info = c.step(0.0025, np.array([np.nan, 0, 0, 0]))
    assert np.all(u == 0) and info.status == Status.NAN_STATE and len(c.transitions) == 1
    c.reset()
    _, info = c.step(0.0, np.zeros(4))                          # hanging at rest: swing up
    assert info.mode == SWING_UP and info.transitions[-1]["reason"] == "start"
    _, info = c.step(0.0025, np.zeros(4))
    assert info.transitions == ()


@pytest.mark.closed_loop
def test_hold_lost_and_settle_to_swing_up():
    c = _controller("pendubot", settle_time_s=0.01)
    c.step(0.0, np.zeros(4))
    c.mode = HOLD                                               # as if the hold were reached
    _, info = c.step(0.01, np.array([math.pi + 0.6, 0.0, 0.0, 0.0]))
    assert info.mode == BRAKE and "upright lost" in info.transitions[-1]["reason"]
    # hanging at rest two turns away: settles and restarts the swing-up (RTI clock reset)
    x = np.array([4 * math.pi + 0.01, -0.02, 0.05, 0.1])
    c.step(0.02, x)
    _, info = c.step(0.04, x)
    assert info.mode == SWING_UP and c.rti.t0 == pytest.approx(0.04)


@pytest.mark.unit
@pytest.mark.parametrize("robot", ROBOTS)
def test_speed_cap_never_drives_the_main_joint_faster_beyond_it(robot):
    """Beyond ``speed_cap_rad_s`` the RTI's command is cut to 0 where it would speed the main
    joint up; against the motion, and below the cap, it passes unchanged."""
    # The jump from 0 to mid-swing would be a stall to the pendubot's hedge (decision 0056).
    no_hedge = {"stall_hedge_s": 0.0}
    capped = _controller(robot, no_hedge, track_pos_tol_rad=100.0, track_vel_tol_rad_s=1e3,
                         velocity_guard_rad_s=45.0)
    free = _controller(robot, no_hedge, track_pos_tol_rad=100.0, track_vel_tol_rad_s=1e3,
                       velocity_guard_rad_s=45.0, speed_cap_rad_s=0.0)
    assert capped.config.speed_cap_rad_s == 25.0          # the shipped robot files set it
    a = capped.robot.active

    def _first_swing_up_command(c: RecoveringController, x: np.ndarray, t: float):
        c.reset()                                         # both wrap the same (cached) RTI
        c.step(0.0, np.zeros(4))                          # hanging at rest: SWING_UP
        return c.feedback(t, x)                           # the reference at t: mid-swing

    rng = np.random.default_rng(3)
    cut = kept = 0
    for _ in range(100):
        x = np.array([*rng.uniform(-3, 3, 2), *rng.uniform(-35, 35, 2)])
        x[2 + a] = rng.choice([-1.0, 1.0]) * rng.uniform(5.0, 35.0)
        t = float(rng.uniform(0.01, 2.5))
        (u, d), (u0, d0) = (_first_swing_up_command(c, x, t) for c in (capped, free))
        assert d.mode == d0.mode == SWING_UP and u[capped.robot.passive] == 0.0
        if abs(x[2 + a]) > 25.0 and u0[a] * x[2 + a] > 0.0:
            assert u[a] == 0.0
            cut += 1
        else:
            assert u[a] == u0[a]
            kept += 1
    assert cut >= 3 and kept >= 3, (cut, kept)


@pytest.mark.closed_loop
def test_speed_cap_keeps_a_stalled_pendubot_swing_up_off_the_velocity_limit():
    """A combined-perturbation plant (Monte Carlo seed 101, draw 37 of ``--robot pendubot,acrobot``)
    whose replayed sample steps stall for 40-50 ms while the swing-up drives the shoulder at
    27 rad/s with full torque: without the cap the held command pumps the passive elbow past the
    platform's 50 rad/s; with it the run stays below the supervisor's 40 rad/s soft limit.  The
    startup identifies the cell as it did before decision 0044 (every jittered step a gap) and
    uses the state across a stall as it did before decision 0055 (the state rolled forward there
    keeps this run off the limit without the cap too), sends the plan's first torque in the
    stall burst as before decision 0056 (the hedge does too), and the estimator has its settings before
    decision 0050: that model and those estimates drove this swing-up into the stall, and that
    scenario is what the cap is tested on."""
    from dataclasses import replace

    from dp_bringup import robustness as rb

    startup_before = {"long_step": 1.5, "transport_long_step": 1e9,  # decision 0044
                      "predict_stalls": False}                        # decision 0055
    before_0050 = {"kin_sigma_q_rad": 0.01, "kin_sigma_t_s": 0.0005, "kin_sigma_age_s": 0.0,
                   "method": "fused", "sigma_acc_fast_factor": 1.0, "sigma_age_s": 0.0}  # 0064
    spec = replace(rb.make_specs(["pendubot", "acrobot"], [], False, 0, 38, 101)[37], duration_s=6.5,
                   startup=startup_before, estimator_overrides=before_0050,
                   nmpc_overrides={"stall_hedge_s": 0.0})             # decision 0056, as 0055
    assert spec.robot == "pendubot" and spec.perturbation["jitter_scale"] > 0.8
    on = rb.run_trial(spec)
    off = rb.run_trial(replace(spec, recovery_overrides={"speed_cap_rad_s": 0.0}))
    assert "velocity limit" in str(off["exception"]), off["exception"]
    assert on["exception"] is None and on["max_abs_dq_rad_s"] < 40.0, on["max_abs_dq_rad_s"]
    assert on["max_abs_u_passive_nm"] == 0.0 and on["max_abs_u_main_nm"] <= 0.13


@pytest.mark.unit
def test_settle_timeout_swings_up_from_a_hanging_state_that_never_comes_to_rest():
    c = _controller("acrobot", settle_timeout_s=1.5)
    shaken = [np.array([0.05, -0.1, 2.0, -3.0]), np.array([-0.05, 0.1, -2.0, 3.0])]
    c.step(0.0, np.array([2.0, 0.0, 0.0, 0.0]))                 # not hanging: brake
    for k in range(1, 200):                                       # hanging from 0.01 s, shaken
        _, info = c.step(0.01 * k, shaken[k % 2])
        if info.mode != BRAKE:
            break
    assert info.mode == SWING_UP and c.transitions[-1]["t"] == pytest.approx(1.51)
    assert "without coming to rest" in c.transitions[-1]["reason"]
    c.reset()                                                     # leaving the box restarts it
    c.step(0.0, np.array([2.0, 0.0, 0.0, 0.0]))
    for k in range(1, 300):
        x = np.array([0.5, 0.0, 0.0, 0.0]) if k == 100 else shaken[k % 2]
        _, info = c.step(0.01 * k, x)
        if info.mode != BRAKE:
            break
    assert c.transitions[-1]["t"] == pytest.approx(2.51)
    off = _controller("acrobot", settle_timeout_s=0.0)            # off: brakes for ever
    off.step(0.0, np.array([2.0, 0.0, 0.0, 0.0]))
    for k in range(1, 400):
        _, info = off.step(0.01 * k, shaken[k % 2])
    assert info.mode == BRAKE and len(off.transitions) == 1


@pytest.mark.closed_loop
@pytest.mark.parametrize("timeout_s", [0.0, 1.5])
def test_acrobot_under_torque_noise_leaves_the_brake_only_with_the_settle_timeout(timeout_s):
    """16 mN m of torque noise keeps the hanging acrobot's elbow above the 0.6-rad/s 'at rest'
    bound: without the timeout the run brakes from the startup's hand-over to its end (8 s
    here, the whole 10-s trial in the robustness grid); with it, it swings up at most 1.5 s
    after the positions have settled."""
    from dp_bringup.robustness import TrialSpec
    from dp_bringup.robustness import build_controller as trial_controller
    from dp_estimator import EstimatorConfig, VelocityEstimator

    spec = TrialSpec(0, "acrobot", "torque_noise", {}, 1,
                     recovery_overrides={"settle_timeout_s": timeout_s})
    ctrl = trial_controller(spec, P)
    plant = SimPlant(SimPlantConfig.from_yaml(robot="acrobot", seed=1, torque_noise_nm=0.016), P)
    try:
        log = run_closed_loop(plant, ctrl, 8.0, VelocityEstimator(EstimatorConfig()))
    finally:
        ctrl.close()
    assert np.all(log.u[:, 0] == 0.0)
    swung = np.flatnonzero(log.mode == SWING_UP.code)
    braking = np.flatnonzero(log.mode == BRAKE.code)
    assert braking.size > 0
    if timeout_s == 0.0:
        assert log.exception is None and swung.size == 0 and log.mode[-1] == BRAKE.code
    else:   # how that swing-up ends under this noise is the robustness grid's business
        assert swung.size > 0 and log.t[swung[0]] - log.t[braking[0]] < 3.5


@pytest.mark.closed_loop
def test_hold_gives_up_after_hold_stuck_s_off_upright():
    c = _controller("acrobot", hold_q1_tol_rad=1.2, hold_q2_tol_rad=3.2, hold_stuck_s=1.0, hold_box_rad=0.2)
    c.step(0.0, np.zeros(4))
    c.mode = HOLD                                               # as if the hold were reached
    bent = np.array([math.pi - 0.34, 1.6, 0.0, 0.0])            # the bent-elbow balance
    for t in (0.01, 0.5, 1.0):
        _, info = c.step(t, bent)
        assert info.mode == HOLD
    _, info = c.step(1.005, np.array([math.pi, 0.05, 0.0, 0.0]))  # back in the box: timer restarts
    for t in (1.01, 1.5, 2.0):
        _, info = c.step(t, bent)
        assert info.mode == HOLD
    _, info = c.step(2.02, bent)
    assert info.mode == BRAKE and "not back upright for 1.01 s" in info.transitions[-1]["reason"]


@pytest.mark.closed_loop
def test_acrobot_hold_rejects_the_passive_pulse():
    """The protocol's +-15 mN m, 0.1-s shoulder pulse in the hold: the elbow swings out past 0.6 rad
    and back (the default hold_q2_tol_rad braked there, benchmarks/hold_rejection.py)."""
    for sign in (1.0, -1.0):
        log, c = _run("acrobot", {"kind": "pulse", "t": 6.0, "joint": 0, "duration_s": 0.1,
                                  "torque_nm": 0.015 * sign}, 9.0)
        _check_recovered("acrobot", log, c, expect_brake=False)
        assert not any(tr["to"] == BRAKE for tr in c.transitions), c.transitions
        assert np.abs(log.x_true[log.t > 6.0, 1]).max() > 0.6      # it did swing out


def _run(robot: str, disturbance: dict, duration: float, start: list[float] | None = None):
    plant = SimPlant(SimPlantConfig(robot=robot, disturbances=disturbances_json(disturbance),
                                    initial_state=start or [0.0, 0.0, 0.0, 0.0]))
    c = _controller(robot)
    log = run_closed_loop(plant, c, duration)
    return log, c


def _check_recovered(robot: str, log, c: RecoveringController, expect_brake: bool = True) -> None:
    active, passive = (0, 1) if robot == "pendubot" else (1, 0)
    assert log.exception is None, log.exception
    assert np.all(log.u[:, passive] == 0.0)
    assert np.abs(log.u[:, active]).max() <= 0.13 + 1e-12
    assert np.abs(log.x_true[:, 2:]).max() < 50.0
    if expect_brake:
        assert any(tr["to"] == BRAKE for tr in c.transitions), c.transitions
    assert c.mode == HOLD, c.transitions
    e1, e2 = _wrapped_error(log.x_true[-1])
    assert e1 < 0.1 and e2 < 0.1, (e1, e2, c.transitions)


@pytest.mark.closed_loop
@pytest.mark.parametrize("robot", ROBOTS)
def test_recovery_from_reset_to_hanging_at_rest(robot):
    log, c = _run(robot, {"kind": "reset", "t": 4.0, "state": [0.0, 0.0, 0.0, 0.0], "hold_s": 1.0}, 11.0)
    _check_recovered(robot, log, c)


@pytest.mark.closed_loop
@pytest.mark.parametrize("robot", ROBOTS)
def test_recovery_from_reset_to_random_state(robot):
    rng = np.random.default_rng(7)
    state = [*rng.uniform(-math.pi, math.pi, 2), 0.0, 0.0]
    log, c = _run(robot, {"kind": "reset", "t": 4.0, "state": state, "hold_s": 1.0}, 13.0)
    _check_recovered(robot, log, c)


@pytest.mark.closed_loop
@pytest.mark.parametrize("robot", ROBOTS)
def test_recovery_from_push_at_upright(robot):
    # 20 s: the acrobot brakes from the upright's energy for ~3.7 s (counter-pumping elbow);
    # its first retry from "near rest" may lose the tracking and brake again (measured: upright
    # in the hold from 17.0 s)
    log, c = _run(robot, {"kind": "push", "t": 4.0, "dq": [0.0, 3.0]}, 20.0)
    _check_recovered(robot, log, c, expect_brake=False)
