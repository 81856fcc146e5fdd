"""Disturbance registry: a kind added in a test works end to end; parse errors name the field;
the protocol draws are those of the inline sampler the registry replaced (same seed, same list)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import pytest

from dp_bringup import benchmark as bm
from dp_bringup.graph import parse_disturbances as parse_presets
from dp_hardware_bridge import disturbances as dist
from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig, disturbances_json, parse_disturbances

pytestmark = pytest.mark.unit

REST = [0.0, 0.0, 0.0, 0.0]


# ---------------------------------------------------------------- kinds defined by the test


@dataclass(frozen=True)
class Stop(dist.Disturbance):
    """Test kind (phase "state"): velocities set to zero; shorthand ``stop@T``; drawn by protocols."""

    joints: tuple[float, ...] = dist.vector(2, "")        # 1: stop this joint

    kind: ClassVar[str] = "stop"
    shorthand: ClassVar[str | None] = "stop@T"
    protocol_keys: ClassVar[tuple[str, ...] | None] = ()

    @classmethod
    def from_shorthand(cls, t: float, arg: str, ctx: dist.ShorthandContext) -> Stop:
        return cls(t=t, joints=(1.0, 1.0))

    def apply(self, plant: SimPlant) -> None:
        plant.x[2:4] *= 1.0 - np.array(self.joints)

    @classmethod
    def sample(cls, t: float, spec: Any, rng: np.random.Generator, robot: str) -> Stop:
        return cls(t=t, joints=(float(rng.integers(0, 2)), 1.0))


@dataclass(frozen=True)
class Bias(dist.Disturbance):
    """Test kind (phase "torque"): a constant torque vector for ``duration_s``."""

    tau_nm: tuple[float, ...] = dist.vector(2, "N m")
    duration_s: float = dist.number("s", nonneg=True)

    kind: ClassVar[str] = "bias"
    phase: ClassVar[str] = "torque"
    length_field: ClassVar[str | None] = "duration_s"

    def torque_at(self, t: float) -> np.ndarray:
        return np.array(self.tau_nm)


@pytest.fixture
def test_kinds():
    dist.register(Stop)
    dist.register(Bias)
    yield
    dist.unregister("stop")
    dist.unregister("bias")


def test_new_kinds_end_to_end_in_sim_plant(test_kinds):
    """Two kinds registered here, used through the plant's JSON parameter, the CLI shorthand, the
    protocol sampler, the event log and the benchmark's recovery times; no other module knows them."""
    text = disturbances_json({"kind": "bias", "t": 0.1, "tau_nm": [0.01, 0.02], "duration_s": 0.01},
                             Stop(t=0.2, joints=(1.0, 1.0)))
    plant = SimPlant(SimPlantConfig.ideal(robot="acrobot", initial_state=[1.0, 0.5, 0.0, 0.0],
                                          disturbances=text))
    t, xs, eff = [], [], []
    for _ in range(120):
        s = plant.step([0.0, 0.0])
        t.append(s.t)
        xs.append(plant.x.copy())
        eff.append(s.effort)
    t, xs, eff = np.array(t), np.array(xs), np.array(eff)
    # torque kind: both components (the passive one too: it acts through the plant, not the
    # robot mask) over the 4 periods starting in [0.1, 0.11)
    on = np.flatnonzero(np.any(eff != 0.0, axis=1))
    k_bias = int(np.argmax(t >= 0.1 - 1e-9))
    np.testing.assert_array_equal(on, np.arange(k_bias + 1, k_bias + 5))
    np.testing.assert_array_equal(eff[on], np.tile([0.01, 0.02], (4, 1)))
    # state kind: the sample at 0.2 s shows zero velocity, falling freely again afterwards
    k_stop = int(np.argmax(t >= 0.2 - 1e-9))
    assert np.all(xs[k_stop - 1, 2:] != 0.0)
    np.testing.assert_array_equal(xs[k_stop, 2:], [0.0, 0.0])
    assert np.all(xs[k_stop + 1, 2:] != 0.0)
    evs = [e for e in plant.events if e["kind"] == "disturbance"]
    assert [e["type"] for e in evs] == ["bias", "stop"]
    assert evs[0]["tau_nm"] == [0.01, 0.02] and evs[1]["t_applied"] == pytest.approx(0.2)
    assert dist.event_end_s(evs[0]) == pytest.approx(0.11)
    rec = bm.recovery_times(t, np.zeros(len(t), dtype=bool), plant.events, float(t[-1]))
    assert [r["type"] for r in rec] == ["bias", "stop"] and rec[0]["t_end"] == pytest.approx(0.11)
    # CLI shorthand and protocol sampling
    assert parse_presets(["stop@3", "pulse@1"], "acrobot")[1] == {"kind": "stop", "t": 3.0,
                                                                  "joints": [1.0, 1.0]}
    prot = {"schedule": {"type": "evenly_spaced_jitter", "count": 4}, "nominal_duration_s": 60.0,
            "kinds": {"stop": {"weight": 1.0}, "push": {"weight": 1.0}}}
    drawn = bm.make_disturbances(prot, 60.0, "pendubot", np.random.SeedSequence(1))
    assert {d["kind"] for d in drawn} <= {"stop", "push"} and len(drawn) == 4
    parse_disturbances(json.dumps(drawn))
    assert "stop" in dist.sampled_kinds() and "bias" not in dist.sampled_kinds()


def test_registry_rejects_taken_names_and_bad_phase():
    with pytest.raises(ValueError, match="taken"):
        dist.register(dist.Push)

    @dataclass(frozen=True)
    class Odd(dist.Disturbance):
        kind: ClassVar[str] = "odd"
        phase: ClassVar[str] = "sometimes"

    with pytest.raises(ValueError, match="phase"):
        dist.register(Odd)
    assert "odd" not in dist.REGISTRY


# ---------------------------------------------------------------- parse errors


@pytest.mark.parametrize("d, match", [
    ({"kind": "kick", "t": 1}, r"'kind' 'kick' is not one of \['jump', 'pulse', 'push', 'reset'\]"),
    ({"t": 1}, "'kind' None"),
    ([1, 2], "expected a JSON object"),
    ({"kind": "pulse", "t": 1.0, "joint": 0}, r"missing fields \['duration_s', 'torque_nm'\]"),
    ({"kind": "push", "t": 1.0, "dq": [0, 1], "dt": 3}, r"unknown fields \['dt'\]"),
    ({"kind": "push", "t": "soon", "dq": [0, 1]}, "'t' must be a number, got 'soon'"),
    ({"kind": "push", "t": math.nan, "dq": [0, 1]}, "'t' must be a finite number"),
    ({"kind": "push", "t": 1.0, "dq": [0, 1, 2]}, "'dq' has 3 values, needs 2"),
    ({"kind": "push", "t": 1.0, "dq": 2.0}, "'dq' must be a list of 2 numbers"),
    ({"kind": "jump", "t": 1.0, "state": [0, 0, "x", 0]}, "'state' must be a number, got 'x'"),
    ({"kind": "pulse", "t": 1.0, "joint": 2, "duration_s": 0.1, "torque_nm": 0.01},
     r"'joint' must be 0 \(shoulder\) or 1 \(elbow\), got 2"),
    ({"kind": "pulse", "t": 1.0, "joint": True, "duration_s": 0.1, "torque_nm": 0.01}, "'joint'"),
    ({"kind": "pulse", "t": 1.0, "joint": 0, "duration_s": -0.1, "torque_nm": 0.01},
     "'duration_s' must be a finite non-negative number"),
    ({"kind": "reset", "t": 1.0, "state": [0, 0, 0, 0], "hold_s": None}, "'hold_s' must be a number"),
])
def test_parse_errors_name_the_field(d, match):
    with pytest.raises(ValueError, match=match):
        dist.from_dict(d)
    with pytest.raises(ValueError, match=match):       # the same through the plant's parameter
        SimPlantConfig(disturbances=json.dumps([d]))


def test_json_parameter_errors():
    with pytest.raises(ValueError, match="not valid JSON"):
        parse_disturbances("[{")
    with pytest.raises(ValueError, match="JSON list"):
        parse_disturbances('{"kind": "push"}')


@pytest.mark.parametrize("items, match", [
    (["kick@3"], r"unknown kind 'kick' \(jump, pulse\)"),
    (["push@3"], "unknown kind 'push'"),                    # a kind without a shorthand
    (["jump@x"], "time 'x' is not a number"),
    (["pulse"], "expected jump@T, pulse@T\\[:mNm\\], jump, pulses or JSON"),
    (["pulse@3:big"], "'mNm' must be a number, got 'big'"),
    (["jump@3:1"], "takes no ':' argument"),
    (['{"kind": "push", "t": 1}'], r"missing fields \['dq'\]"),
])
def test_shorthand_errors(items, match):
    with pytest.raises(ValueError, match=match):
        parse_presets(items, "pendubot")


def test_json_form_round_trips():
    """The JSON format of each kind is unchanged and parses back to an equal object."""
    forms = [{"kind": "jump", "t": 5.0, "state": [math.pi - 0.25, 0.25, 0.0, 0.0]},
             {"kind": "reset", "t": 2.0, "state": [0.1, 0.2, 0.0, 0.0], "hold_s": 1.0},
             {"kind": "push", "t": 3.0, "dq": [0.0, 2.0]},
             {"kind": "pulse", "t": 7.0, "joint": 1, "duration_s": 0.1, "torque_nm": 0.015}]
    for d in forms:
        obj = dist.from_dict(d)
        assert obj.as_dict() == d and list(obj.as_dict()) == list(d)        # same keys, same order
        assert dist.from_dict(obj.as_dict()) == obj
    assert [dist.from_dict(d).end_s for d in forms] == [5.0, 3.0, 3.0, pytest.approx(7.1)]
    assert dist.Pulse.describe(forms[3]) == "pulse +15 mN m on joint 1 for 0.1 s"
    assert dist.Push.describe(forms[2]) == "push"


def test_protocol_check_names_kind_and_key(tmp_path):
    base = {"name": "x", "nominal_duration_s": 60.0,
            "schedule": {"type": "evenly_spaced_jitter", "count": 3}}
    p = tmp_path / "p.yaml"
    p.write_text(json.dumps({**base, "kinds": {"jump": {"weight": 1.0}}}))
    with pytest.raises(ValueError, match=r"unknown disturbance kind\(s\) \['jump'\]"):
        bm.load_protocol(str(p))
    p.write_text(json.dumps({**base, "kinds": {"push": {"magnitude_range": [0, 1]}}}))
    with pytest.raises(ValueError, match=r"kinds.push: unknown key\(s\) \['magnitude_range'\]"):
        bm.load_protocol(str(p))


# ---------------------------------------------------------------- same draws as before


def _inline_sampler(protocol: dict, duration_s: float, robot: str, seed_seq) -> list[dict]:
    """The benchmark's sampler before the registry (verbatim), the independent reference."""
    from dp_model.robots import get_robot

    rng = np.random.default_rng(seed_seq)
    times = bm.event_times(protocol, duration_s, rng)
    kinds = protocol["kinds"]
    names = sorted(kinds)
    w = np.array([float(kinds[k].get("weight", 1.0)) for k in names])
    out: list[dict[str, Any]] = []
    for t in times:
        kind = names[int(rng.choice(len(names), p=w / w.sum()))]
        k = kinds[kind]
        if kind == "reset":
            lo, hi = k.get("position_range", [-math.pi, math.pi])
            vlo, vhi = k.get("velocity_range", [0.0, 0.0])
            state = [*rng.uniform(lo, hi, 2), *rng.uniform(vlo, vhi, 2)]
            out.append({"kind": "reset", "t": float(t), "state": [float(v) for v in state],
                        "hold_s": float(k.get("hold_s", 1.0))})
        elif kind == "push":
            joint = int(rng.choice(k.get("joints", [0, 1])))
            lo, hi = k.get("magnitude_range_rad_s", [0.0, 3.0])
            dq = [0.0, 0.0]
            dq[joint] = float(rng.uniform(lo, hi) * rng.choice([-1.0, 1.0]))
            out.append({"kind": "push", "t": float(t), "dq": dq})
        else:
            j = k.get("joint", "passive")
            joint = get_robot(robot).passive if j == "passive" else (
                get_robot(robot).active if j == "active" else int(j))
            out.append({"kind": "pulse", "t": float(t), "joint": joint,
                        "duration_s": float(k.get("duration_s", 0.1)),
                        "torque_nm": float(k["torque_nm"]) * float(rng.choice([-1.0, 1.0]))})
    return out


@pytest.mark.parametrize("name", ["default", "aio3"])
def test_protocol_draws_identical_to_the_inline_sampler(name):
    prot = bm.load_protocol(name)
    for robot in ("acrobot", "pendubot"):
        for seed in range(10):
            for dur in (30.0, 300.0):
                ss = np.random.SeedSequence([seed, 203, 0])
                new = bm.make_disturbances(prot, dur, robot, ss.spawn(2)[0])
                old = _inline_sampler(prot, dur, robot, np.random.SeedSequence([seed, 203, 0]).spawn(2)[0])
                assert json.dumps(new) == json.dumps(old)          # values, types and key order
