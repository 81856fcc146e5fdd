"""One schema per component (dp_model.settings): validation, shipped YAML files, one default."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import pytest
import yaml

from dp_bringup import params_files
from dp_estimator.estimator import EstimatorConfig, VelocityEstimator
from dp_estimator.node import EstimatorNodeConfig
from dp_hardware_bridge.cloudpendulum import BridgeConfig
from dp_hardware_bridge.cloudpendulum_node import BridgeNodeConfig
from dp_hardware_bridge.sim_node import SimNodeConfig
from dp_hardware_bridge.sim_plant import SimPlantConfig, yaml_defaults
from dp_hardware_bridge.supervisor import SafetySupervisor, SupervisorConfig
from dp_model import robots
from dp_model.settings import (
    check_settings,
    defaults,
    from_mapping,
    params_yaml_text,
    schema,
    setting,
    yaml_scalar,
)
from dp_nmpc.config import NmpcConfig, config_path, load_config
from dp_nmpc.node import NmpcNodeConfig
from dp_reference.node import ReferenceServerConfig

pytestmark = pytest.mark.unit

ALL_CONFIGS = (EstimatorConfig, EstimatorNodeConfig, SupervisorConfig, SimPlantConfig, SimNodeConfig,
               BridgeConfig, BridgeNodeConfig, ReferenceServerConfig, NmpcConfig, NmpcNodeConfig)


@dataclass(frozen=True)
class _Demo:
    period_s: float = setting(0.01, "period", unit="s", min=0.0, min_exclusive=True)
    n: int = setting(3, "count", min=1, max=5)
    kind: str = setting("a", "kind", choices=("a", "b"))
    gains: tuple[float, float] = setting((1.0, 2.0), "gains", min=0.0, length=2)

    def __post_init__(self) -> None:
        check_settings(self)


def test_validation_names_class_and_field():
    _Demo()
    for kw, text in ((dict(period_s=0.0), "_Demo.period_s = 0.0: must be > 0 s"),
                     (dict(n=6), "_Demo.n = 6: must be <= 5"),
                     (dict(kind="c"), "_Demo.kind = 'c': expected one of"),
                     (dict(gains=(1.0,)), "_Demo.gains: expected 2 values"),
                     (dict(gains=(1.0, -1.0)), "_Demo.gains = (1.0, -1.0): must be >= 0"),
                     (dict(period_s=math.nan), "_Demo.period_s = nan")):
        with pytest.raises(ValueError) as e:
            _Demo(**kw)
        assert text in str(e.value)


def test_from_mapping_checks_keys_and_types():
    assert from_mapping(_Demo, {"n": 2, "gains": [3, 4], "period_s": "1e-3"}) == \
        _Demo(n=2, gains=(3.0, 4.0), period_s=1e-3)
    with pytest.raises(ValueError, match=r"f.yaml: unknown _Demo field\(s\) \['m'\]"):
        from_mapping(_Demo, {"m": 1}, "f.yaml")
    with pytest.raises(ValueError, match="f.yaml: _Demo.n: expected int, got True"):
        from_mapping(_Demo, {"n": True}, "f.yaml")
    with pytest.raises(ValueError, match="f.yaml: _Demo.gains: expected"):
        from_mapping(_Demo, {"gains": "1, 2"}, "f.yaml")


@pytest.mark.parametrize("v", [0.0025, 1e-5, 1e5, 9.587379924285257e-05, -2.0, 3, True, "x", [1.0, 2e-7]])
def test_yaml_scalar_reads_back_as_the_same_type(v):
    back = yaml.safe_load(yaml_scalar(v))
    assert back == v and type(back) is type(v)


@pytest.mark.parametrize("cls", ALL_CONFIGS, ids=lambda c: c.__name__)
def test_every_setting_has_a_description_and_valid_default(cls):
    for name, (_, s) in schema(cls).items():
        assert s.description, f"{cls.__name__}.{name} has no description"
    cls()


def test_shipped_params_files_are_generated_from_the_schema():
    assert params_files.main(["--check"]) == 0, "run python -m dp_bringup.params_files"
    for path, node, classes, header in params_files.shipped():
        assert path.read_text() == params_yaml_text(node, classes, header)
        values = yaml_defaults(path, node)
        merged: dict = {}
        for cls in classes:
            merged.update(defaults(cls))
        assert sorted(values) == sorted(merged), path    # every key in the schema, and all of it
        for cls in classes:                              # YAML and dataclass defaults agree
            picked = {k: v for k, v in values.items() if k in defaults(cls)}
            assert from_mapping(cls, picked, str(path)) == cls(), path


def test_estimator_yaml_has_the_gate_settings():
    path = params_files.shipped()[0][0]
    values = yaml_defaults(path, "estimator")
    assert values["gate_sigma"] == EstimatorConfig().gate_sigma == 8.0
    assert values["max_gated"] == EstimatorConfig().max_gated == 3


@pytest.mark.parametrize("robot", ["acrobot", "pendubot"])
def test_nmpc_robot_file_holds_only_overrides(robot):
    """Each NMPC setting has one default (NmpcConfig); the robot file only what differs."""
    section = yaml.safe_load(config_path(robot).read_text())["nmpc"]
    base = NmpcConfig()
    for k in section:
        assert k in defaults(NmpcConfig), f"{robot}.yaml: unknown {k}"
        loaded = getattr(load_config(robot), k)
        assert loaded != getattr(base, k), f"{robot}.yaml: {k} repeats the NmpcConfig default"
    assert "horizon" not in section
    assert load_config(robot).horizon == NmpcConfig().horizon == 18


def test_platform_limits_and_period_from_dp_model_robots():
    assert SimPlantConfig().torque_limit_nm == robots.PLATFORM_TORQUE_LIMIT_NM == 0.15
    assert SimPlantConfig().velocity_limit_rad_s == robots.PLATFORM_VELOCITY_LIMIT_RAD_S == 50.0
    assert BridgeConfig().torque_limit_nm == robots.PLATFORM_TORQUE_LIMIT_NM
    assert SupervisorConfig().torque_limit_nm == NmpcConfig().main_torque_limit_nm == \
        robots.MAIN_TORQUE_LIMIT_NM == 0.13
    for period in (SimPlantConfig().period_s, SupervisorConfig().control_period_s,
                   BridgeConfig().control_period_s, NmpcConfig().control_period_s):
        assert period == robots.CONTROL_PERIOD_S == 0.0025
    with pytest.raises(ValueError, match="main_torque_limit_nm"):
        NmpcConfig(main_torque_limit_nm=0.16)


def test_supervisor_set_config_applies_limits_and_refuses_fixed_fields():
    sup = SafetySupervisor(SupervisorConfig(robot="pendubot"))
    sup.on_state(0.0, [0.0, 0.0], [0.0, 0.0], 0.0)
    assert sup.on_command(0.0, [0.12, 0.0], 0.0)[0] == pytest.approx(0.12)
    sup.set_config(dataclasses.replace(sup.config, torque_limit_nm=0.05))
    assert sup.on_command(0.0, [0.12, 0.0], 0.0)[0] == pytest.approx(0.05)
    with pytest.raises(ValueError, match="robot"):
        sup.set_config(dataclasses.replace(sup.config, robot="acrobot"))


def test_estimator_set_config_changes_the_estimate_and_refuses_fixed_fields():
    """A larger position noise makes the filter trust the hardware velocity more."""
    def run(est: VelocityEstimator) -> float:
        est.update(0.0, [0.0, 0.0], [0.0, 0.0], [0.0, 0.0])
        for k in range(1, 5):
            t = 0.0025 * k
            _, dq = est.update(t, [0.01 * k, 0.0], [0.0, 0.0], [0.0, 0.0])
        return float(dq[0])

    base = run(VelocityEstimator(EstimatorConfig()))
    est = VelocityEstimator(EstimatorConfig())
    est.set_config(dataclasses.replace(est.config, sigma_q_rad=0.2))
    assert est.config.sigma_q_rad == 0.2
    changed = run(est)
    ref = run(VelocityEstimator(EstimatorConfig(sigma_q_rad=0.2)))
    assert changed == pytest.approx(ref) and abs(changed - base) > 0.1
    with pytest.raises(ValueError, match="method"):
        est.set_config(dataclasses.replace(est.config, method="seed"))
