"""SimPlant (pure library): model fidelity and each realism setting doing what it says."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import dp_model
from dp_hardware_bridge.sim_plant import (
    Sample,
    SimPlant,
    SimPlantConfig,
    disturbances_json,
    parse_disturbances,
    yaml_defaults,
)

pytestmark = pytest.mark.unit

P = dp_model.load_shipped()
QZ = 2 * math.pi / 65536
REST = [0.0, 0.0, 0.0, 0.0]


def run(plant: SimPlant, taus) -> tuple[list[Sample], np.ndarray]:
    """Samples 0..n and true states 0..n under commands taus (n, 2)."""
    samples, xs = [plant.measure()], [plant.x.copy()]
    for tau in taus:
        samples.append(plant.step(tau))
        xs.append(plant.x.copy())
    return samples, np.array(xs)


def stack(samples: list[Sample], name: str) -> np.ndarray:
    return np.array([getattr(s, name) for s in samples])


def test_defaults_match_shipped_yaml():
    assert SimPlantConfig.from_yaml() == SimPlantConfig()
    assert yaml_defaults()["quantisation_rad"] == QZ


def test_zero_command_reproduces_rollout():
    x0 = [1.2, -0.4, 0.5, -1.0]
    plant = SimPlant(SimPlantConfig.ideal(initial_state=x0, substeps=5))
    samples, xs = run(plant, np.zeros((400, 2)))
    ref = dp_model.rollout(x0, np.zeros((400, 2)), 0.0025, P, substeps=5)
    assert np.abs(xs - ref).max() < 1e-9
    assert np.abs(stack(samples, "q") - ref[:, :2]).max() < 1e-9
    assert np.abs(stack(samples, "dq") - ref[:, 2:]).max() < 1e-9
    np.testing.assert_allclose(stack(samples, "t"), 0.0025 * np.arange(401), rtol=0, atol=1e-12)


def test_torque_reproduces_rollout_acrobot_and_pendubot():
    rng = np.random.default_rng(0)
    taus = rng.uniform(-0.1, 0.1, size=(200, 2))
    for robot, active in (("acrobot", 1), ("pendubot", 0)):
        plant = SimPlant(SimPlantConfig.ideal(robot=robot, initial_state=[0.5, 0.2, 0, 0]))
        samples, xs = run(plant, taus)
        applied = np.zeros_like(taus)
        applied[:, active] = taus[:, active]
        ref = dp_model.rollout([0.5, 0.2, 0, 0], applied, 0.0025, P, substeps=5)
        assert np.abs(xs - ref).max() < 1e-9
        np.testing.assert_array_equal(stack(samples, "effort")[1:], applied)


def test_passive_joint_ignored_or_clipped_assist():
    plant = SimPlant(SimPlantConfig.ideal(robot="acrobot", initial_state=REST))
    _, xs = run(plant, [[0.1, 0.0]] * 50)
    assert np.all(xs == 0.0)                       # shoulder torque never reaches the acrobot
    assert np.all(plant.measure().effort == 0.0)
    plant = SimPlant(SimPlantConfig.ideal(robot="pendubot", initial_state=REST))
    _, xs = run(plant, [[0.0, -0.1]] * 50)
    assert np.all(xs == 0.0)
    plant = SimPlant(SimPlantConfig.ideal(robot="acrobot", passive_assist_nm=0.003, initial_state=REST))
    s = plant.step([-0.1, 0.02])
    np.testing.assert_array_equal(s.effort, [-0.003, 0.02])
    with pytest.raises(ValueError, match="passive_assist_nm"):
        SimPlantConfig(passive_assist_nm=0.006)


def test_quantisation_and_wrapping():
    x0 = [3.0, 0.0, 12.0, 0.0]                     # the shoulder turns over: passes +-pi
    base = dict(initial_state=x0, velocity_noise_rad_s=0.0)
    samples, xs = run(SimPlant(SimPlantConfig(**base)), np.zeros((300, 2)))
    q = stack(samples, "q")
    counts = q / QZ
    assert np.abs(counts - np.round(counts)).max() < 1e-6        # multiples of 2 pi / 65536
    assert q.min() >= -math.pi and q.max() < math.pi              # wrapped to [-pi, pi)
    err = dp_model.wrap_angle(q - xs[:, :2])
    assert np.abs(err).max() <= QZ / 2 + 1e-12
    assert np.abs(err).max() > QZ / 4                              # it really changes positions
    assert np.abs(xs[:, :2]).max() > 4                             # and the true state is continuous
    # off: exact wrapped values; unwrapped: the continuous angles
    q_off = stack(run(SimPlant(SimPlantConfig(**base, quantisation_rad=0.0)), np.zeros((300, 2)))[0], "q")
    np.testing.assert_allclose(q_off, dp_model.wrap_angle(xs[:, :2]), atol=1e-12)
    q_raw = stack(run(SimPlant(SimPlantConfig(**base, quantisation_rad=0.0, wrap_positions=False)),
                      np.zeros((300, 2)))[0], "q")
    np.testing.assert_array_equal(q_raw, xs[:, :2])


def test_velocity_noise_statistics_and_seed():
    std = 0.05
    cfg = SimPlantConfig.ideal(initial_state=REST, velocity_noise_rad_s=std, seed=3)
    samples, xs = run(SimPlant(cfg), np.zeros((4000, 2)))
    assert np.all(xs == 0.0)                       # noise is on the measurement only
    noise = stack(samples, "dq").ravel()
    assert abs(noise.std() - std) < 0.05 * std     # 8002 draws: std of the estimate ~0.8 %
    assert abs(noise.mean()) < 4 * std / math.sqrt(noise.size)
    again = stack(run(SimPlant(cfg), np.zeros((4000, 2)))[0], "dq")
    np.testing.assert_array_equal(again.ravel(), noise)
    other = stack(run(SimPlant(dataclasses.replace(cfg, seed=4)), np.zeros((4000, 2)))[0], "dq")
    assert not np.array_equal(other.ravel(), noise)


@pytest.mark.parametrize("latency", [1, 3])
def test_command_latency_delays_by_whole_periods(latency: int):
    taus = np.zeros((120, 2))
    taus[20:, 1] = 0.05                            # elbow step at sample 20
    _, x0 = run(SimPlant(SimPlantConfig.ideal(initial_state=REST)), taus)
    samples, xl = run(SimPlant(SimPlantConfig.ideal(initial_state=REST, command_latency_steps=latency)), taus)
    assert np.all(xl[: 21 + latency] == 0.0)       # nothing moves before period 20 + latency
    np.testing.assert_array_equal(xl[latency:], x0[: len(x0) - latency])
    effort = stack(samples, "effort")[:, 1]
    assert effort[20 + latency] == 0.0 and effort[21 + latency] == 0.05


def test_measurement_latency_keeps_stamps_and_delays_values():
    cfg = SimPlantConfig.ideal(initial_state=[1.0, 0.0, 0.0, 0.0])
    s0, _ = run(SimPlant(cfg), np.zeros((50, 2)))
    s2, _ = run(SimPlant(dataclasses.replace(cfg, measurement_latency_steps=2)), np.zeros((50, 2)))
    np.testing.assert_array_equal(stack(s2, "t"), stack(s0, "t"))
    np.testing.assert_array_equal(stack(s2, "q")[2:], stack(s0, "q")[:-2])
    np.testing.assert_array_equal(stack(s2, "q")[:2], stack(s0, "q")[[0, 0]])


def test_jitter_varies_period_deterministically():
    cfg = SimPlantConfig.ideal(initial_state=REST, jitter_s=2e-4, seed=1)
    t1 = stack(run(SimPlant(cfg), np.zeros((2000, 2)))[0], "t")
    t2 = stack(run(SimPlant(cfg), np.zeros((2000, 2)))[0], "t")
    np.testing.assert_array_equal(t1, t2)
    dt = np.diff(t1)
    assert abs(dt.mean() - 0.0025) < 2e-5 and abs(dt.std() - 2e-4) < 2e-5


def test_full_realism_is_seed_deterministic():
    cfg = SimPlantConfig(initial_state=[2.0, 0.5, 0.0, 0.0], jitter_s=1e-4, measurement_latency_steps=1,
                         seed=11)
    taus = np.random.default_rng(0).uniform(-0.05, 0.05, size=(300, 2))
    a, xa = run(SimPlant(cfg), taus)
    b, xb = run(SimPlant(cfg), taus)
    np.testing.assert_array_equal(xa, xb)
    for name in ("t", "q", "dq", "effort"):
        np.testing.assert_array_equal(stack(a, name), stack(b, name))


def test_velocity_exception_on_high_energy_free_fall():
    plant = SimPlant(SimPlantConfig(initial_state=[3.1, 0.0, 0.0, 30.0]))
    assert plant.exception is None
    for _ in range(400):
        s = plant.step([0.0, 0.05])
        if plant.exception:
            break
    assert plant.exception is not None and "velocity" in plant.exception and "rad/s" in plant.exception
    info = plant.exception_info
    assert info["reason"] == "velocity" and abs(info["value"]) > 50 and info["t"] == pytest.approx(s.t)
    assert np.abs(s.dq).max() > 50
    assert any(e["kind"] == "exception" for e in plant.events)
    for _ in range(10):                            # torque zeroed from then on
        assert np.all(plant.step([0.0, 0.1]).effort == 0.0)
    assert plant.exception == info["message"]      # first exception kept


def test_torque_exception():
    plant = SimPlant(SimPlantConfig.ideal(initial_state=REST))
    plant.step([0.0, 0.149])
    assert plant.exception is None
    s = plant.step([0.0, -0.16])
    assert s.effort[1] == -0.16                    # measured once, then the platform stops
    assert plant.exception is not None and "torque" in plant.exception and "0.16" in plant.exception
    assert plant.exception_info["t"] == pytest.approx(2 * 0.0025)
    assert np.all(plant.step([0.0, 0.05]).effort == 0.0)


def test_disturbances_at_their_times():
    x_jump = [1.0, -0.5, 0.0, 0.0]
    dist = disturbances_json(
        {"kind": "jump", "t": 0.05, "state": x_jump},
        {"kind": "push", "t": 0.1, "dq": [0.0, 2.0]},
        {"kind": "pulse", "t": 0.2, "joint": 0, "duration_s": 0.01, "torque_nm": 0.02},
        {"kind": "reset", "t": 0.3, "state": [0.2, 0.0, 0.0, 0.0], "hold_s": 0.05},
    )
    cfg = SimPlantConfig.ideal(initial_state=REST, disturbances=dist)
    samples, xs = run(SimPlant(cfg), np.full((200, 2), 0.01))
    t = stack(samples, "t")
    k_jump, k_push, k_pulse, k_reset = (int(np.argmax(t >= s - 1e-9)) for s in (0.05, 0.1, 0.2, 0.3))
    # before the jump: the elbow command alone drives it; at the jump sample the state is set
    np.testing.assert_array_equal(xs[k_jump], x_jump)
    assert np.any(xs[k_jump - 1] != x_jump)
    # push: velocity jump added on top of the integrated state
    ref = dp_model.rollout(xs[k_push - 1], [[0.0, 0.01]], 0.0025, P, substeps=5)[1]
    np.testing.assert_allclose(xs[k_push], ref + [0, 0, 0, 2.0], atol=1e-12)
    # pulse: 4 periods of 0.02 N m on the shoulder, visible in the measured effort
    eff = stack(samples, "effort")
    pulse_on = np.flatnonzero(eff[:, 0] != 0.0)
    np.testing.assert_array_equal(pulse_on, np.arange(k_pulse + 1, k_pulse + 5))
    assert np.all(eff[pulse_on, 0] == 0.02)
    # reset: held at the target, at rest, controller torque ignored, released after hold_s
    k_release = k_reset + 20
    np.testing.assert_array_equal(xs[k_reset:k_release], np.tile([0.2, 0, 0, 0], (20, 1)))
    assert np.all(eff[k_reset + 1:k_release + 1] == 0.0)
    assert np.any(xs[k_release + 1] != xs[k_release]) and eff[k_release + 1, 1] == 0.01
    kinds = [e.get("type") for e in SimPlant(cfg).events + run_events(cfg)]
    assert kinds.count("jump") == kinds.count("push") == kinds.count("pulse") == kinds.count("reset") == 1
    assert "reset_released" in kinds


def run_events(cfg: SimPlantConfig) -> list[dict]:
    plant = SimPlant(cfg)
    run(plant, np.zeros((200, 2)))
    return plant.events


def test_disturbance_validation():
    with pytest.raises(ValueError, match="kind"):
        parse_disturbances('[{"kind": "kick", "t": 1}]')
    with pytest.raises(ValueError, match="missing"):
        disturbances_json({"kind": "pulse", "t": 1.0, "joint": 0})
    with pytest.raises(ValueError, match="JSON"):
        SimPlantConfig(disturbances="[{")
    assert [d.kind for d in parse_disturbances(disturbances_json(
        {"kind": "push", "t": 2.0, "dq": [1, 0]}, {"kind": "jump", "t": 1.0, "state": [0, 0, 0, 0]}))] == \
        ["jump", "push"]


def test_reset_method_restarts_identically():
    cfg = SimPlantConfig(initial_state=[1.0, 0.0, 0.0, 0.0], seed=5)
    plant = SimPlant(cfg)
    a, _ = run(plant, np.zeros((50, 2)))
    plant.reset()
    b, _ = run(plant, np.zeros((50, 2)))
    np.testing.assert_array_equal(stack(a, "dq"), stack(b, "dq"))
    plant.reset([0.5, 0.0, 0.0, 0.0])
    assert plant.t == 0.0 and plant.x[0] == 0.5
