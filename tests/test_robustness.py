"""dp-bringup robustness: each family perturbs what it claims, the grid, the runners agree."""

from __future__ import annotations

import json

import numpy as np
import pytest

import dp_model
from dp_bringup import robustness as rb
from dp_hardware_bridge.sim_plant import SimPlant, SimPlantConfig, load_step_sequence

P = dp_model.load_shipped()


def _without_wall(r: dict) -> dict:
    return {k: v for k, v in r.items() if k != "wall_s"}


@pytest.mark.unit
def test_grid_sizes_and_ranges():
    sizes = {f: len(rb.family_grid(f)) for f in rb.FAMILIES}
    assert sizes == {"model": 147, "velocity_noise": 21, "torque_noise": 21, "torque_response": 21,
                     "delay": 9, "velocity_lag": 21, "jitter": 21}
    model = rb.family_grid("model")
    for p in rb.BASE_PARAMS:
        v = [x for k, x in model if k == p]
        assert len(v) == 21 and v[0] == 0.8 and v[-1] == 1.2 and 1.0 in v
    fr = [x for k, x in model if k == "friction"]
    assert fr[0] == 0.25 and fr[-1] == 4.0 and {0.5, 1.0, 2.0} <= set(fr)
    assert [x for _, x in rb.family_grid("delay")] == list(range(9))     # 0-20 ms, whole samples
    for f, top in (("velocity_noise", 0.5), ("torque_noise", 0.02), ("torque_response", 0.025),
                   ("velocity_lag", 0.006), ("jitter", 2.0)):
        v = [x for _, x in rb.family_grid(f)]
        assert v[0] == 0.0 and v[-1] == pytest.approx(top, abs=1e-15)
    quick = rb.make_specs(["acrobot", "pendubot"], list(rb.FAMILIES), True, 0)
    assert len(quick) == 64
    for f in rb.FAMILIES:       # the quick grid is a subset of the full one
        assert set(rb.family_grid(f, quick=True)) <= set(rb.family_grid(f))


@pytest.mark.unit
@pytest.mark.parametrize("factor", [0.25, 0.5, 2.0, 4.0])
def test_friction_factor_scales_exactly_b_and_cf_of_both_joints(factor: float):
    params, over = rb.plant_setup({"friction": factor}, P)
    assert over == {}
    base, new = P.values(), params.values()
    for name in dp_model.PARAM_NAMES:
        want = base[name] * factor if name in ("b1", "b2", "cf1", "cf2") else base[name]
        assert new[name] == want, name


@pytest.mark.unit
@pytest.mark.parametrize("name", rb.BASE_PARAMS)
def test_base_parameter_factor_scales_only_that_parameter(name: str):
    params, _ = rb.plant_setup({name: 1.2}, P)
    base, new = P.values(), params.values()
    assert new[name] == base[name] * 1.2
    assert all(new[n] == base[n] for n in dp_model.PARAM_NAMES if n != name)


@pytest.mark.unit
def test_knobs_map_to_the_plant_settings():
    _, over = rb.plant_setup({"velocity_noise_rad_s": 0.3}, P)
    assert over == {"velocity_noise_rad_s": 0.3}
    _, over = rb.plant_setup({"torque_noise_nm": 0.01}, P)
    assert over == {"torque_noise_nm": 0.01}
    _, over = rb.plant_setup({"torque_time_constant_s": 0.02}, P)
    assert over == {"torque_time_constant_s": 0.02}
    _, over = rb.plant_setup({"velocity_lag_s": 0.006}, P)
    assert over == {"velocity_lag_s": 0.006}
    _, over = rb.plant_setup({"jitter_scale": 1.5}, P)
    assert over == {"jitter_replay": "cell202", "jitter_replay_scale": 1.5, "jitter_replay_start": 0}
    with pytest.raises(ValueError, match="unknown perturbation knob"):
        rb.plant_setup({"gravity": 1.1}, P)
    with pytest.raises(ValueError, match="whole number"):
        rb.plant_setup({"measurement_delay_steps": 1.5}, P)


@pytest.mark.unit
def test_ten_ms_delay_shifts_the_measurement_by_exactly_four_samples():
    assert 10.0 in [v * 2.5 for _, v in rb.family_grid("delay")]       # a grid value
    _, over = rb.plant_setup({"measurement_delay_steps": 10.0 / 2.5}, P)
    assert over == {"measurement_latency_steps": 4}
    now, late = SimPlant(SimPlantConfig(seed=5), P), SimPlant(SimPlantConfig(seed=5, **over), P)
    taus = np.zeros((120, 2))
    taus[:, 1] = 0.03 * np.sin(np.arange(120) / 15)
    a = [now.measure()] + [now.step(u) for u in taus]
    b = [late.measure()] + [late.step(u) for u in taus]
    for k in range(4, len(a)):
        assert b[k].t == a[k].t
        np.testing.assert_array_equal(b[k].q, a[k - 4].q)
        np.testing.assert_array_equal(b[k].dq, a[k - 4].dq)


@pytest.mark.unit
@pytest.mark.parametrize("scale", [0.0, 1.0, 2.0])
def test_jitter_trial_runs_until_the_plant_clock_reaches_ten_s(scale: float):
    _, over = rb.plant_setup({"jitter_scale": scale, "jitter_start": 100}, P)
    cfg = SimPlantConfig.ideal(**over)
    n = rb.steps_for(cfg, 10.0)
    plant = SimPlant(cfg, P)
    ts = [plant.t]
    for _ in range(n):
        plant.step(np.zeros(2))
        ts.append(plant.t)
    assert ts[-2] < 10.0 - 1e-9 <= ts[-1]
    steps = load_step_sequence("cell202")
    want = 0.0025 + scale * (steps[100:100 + 50] - 0.0025)
    np.testing.assert_allclose(np.diff(ts)[:50], want, rtol=0, atol=1e-12)


@pytest.mark.unit
def test_monte_carlo_draws_every_family_reproducibly():
    a = rb.make_specs(["acrobot"], [], False, 0, monte_carlo=5, mc_seed=3)
    b = rb.make_specs(["acrobot"], [], False, 0, monte_carlo=5, mc_seed=3)
    c = rb.make_specs(["acrobot"], [], False, 0, monte_carlo=5, mc_seed=4)
    assert a == b and a != c and len(a) == 5
    for s in a:
        fams = {rb.KNOBS[k][0] for k in s.perturbation if k in rb.KNOBS}
        assert fams == set(rb.FAMILIES)
        rb.plant_setup(s.perturbation, P)            # every draw is a valid plant


@pytest.mark.unit
def test_monte_carlo_reading_age_is_added_without_moving_the_other_draws():
    base = rb.make_specs(["acrobot", "pendubot"], [], False, 0, monte_carlo=20, mc_seed=3)
    aged = rb.make_specs(["acrobot", "pendubot"], [], False, 0, monte_carlo=20, mc_seed=3,
                         mc_reading_age_s=0.003)
    ages = []
    for b, a in zip(base, aged, strict=True):
        rest = {k: v for k, v in a.perturbation.items() if k != "reading_age_max_s"}
        assert rest == b.perturbation and a.seed == b.seed
        ages.append(a.perturbation["reading_age_max_s"])
        _, over = rb.plant_setup(a.perturbation, P)
        assert over["reading_age_max_s"] == ages[-1]   # reaches the plant
    assert 0.0 <= min(ages) and max(ages) <= 0.003 and len(set(ages)) == len(ages)
    assert "reading_age_max_s" not in base[0].perturbation


@pytest.mark.unit
def test_first_swing_up_timeline_and_its_stalls():
    t = np.concatenate([np.arange(0.0, 1.0, 0.0025), [1.05, 1.0525, 1.1025], 1.105 + np.arange(400) * 0.0025])
    mode = np.full(t.size, 3)
    mode[100:] = 2
    mode[200:] = 0                     # first swing-up from t[200] = 0.5 s
    mode[700:] = 2                     # lost (a brake) at t[700]; then a second one and a hold
    mode[750:] = 0
    mode[790:] = 1
    tr = [{"t": 0.0, "from": None, "to": "BRAKE", "reason": "start"},
          {"t": 0.5, "from": "BRAKE", "to": "SWING_UP", "reason": "settled"},
          {"t": float(t[700]), "from": "SWING_UP", "to": "BRAKE", "reason": "tracking lost"},
          {"t": float(t[790]), "from": "SWING_UP", "to": "HOLD", "reason": "reached"}]
    fs = rb.first_swing_up(t, mode, tr)
    assert fs == {"start_s": 0.5, "end_s": float(t[700]), "ended": "BRAKE", "reason": "tracking lost",
                  "stalls": 2}
    assert rb.first_swing_up(t, np.full(t.size, 3)) is None
    mode[700:] = 0                     # never left: it ends with the run, stalls counted to the end
    assert rb.first_swing_up(t, mode)["ended"] == "END"
    res = [{"robot": "pendubot", "family": "monte_carlo", "success": s_, "first_attempt": f,
            "entered_box": True, "first_swing_up": {"stalls": n}, "name": "x"}
           for s_, f, n in ((True, True, 3), (True, False, 2), (False, False, 0), (False, False, 1))]
    assert rb.scores(res, "pendubot")["monte_carlo"]["first_lost_with_stalls"] == 2


@pytest.mark.unit
def test_scores_are_family_means_and_overall_their_mean():
    res = [{"robot": "acrobot", "family": f, "success": ok, "entered_box": True}
           for f, oks in (("model", [1, 0, 0, 0]), ("delay", [1, 1])) for ok in oks]
    s = rb.scores(res, "acrobot")
    assert s["families"]["model"]["score"] == 0.25 and s["families"]["delay"]["score"] == 1.0
    assert s["overall"] == pytest.approx(0.625)


@pytest.mark.robustness_grid
@pytest.mark.closed_loop
def test_quick_grid_both_robots_jobs_2_table_and_determinism(tmp_path):
    """The CI-sized grid (32 trials per robot) with --jobs 2; every trial is judged and recorded.

    Not asserted: that all succeed (issue 18: the acrobot is not robust enough yet; at 4aabe30
    0.810 overall, the pendubot 1.000; at 70bca14 0.762 and 0.952, their velocity-noise trials
    at 0.5 rad/s being marginal, decision 0031).  Asserted: the model family keeps what the
    identification before the swing-up gained (quick grid before it: acrobot 2/14, pendubot
    8/14; since 4aabe30 14/14 both), and the pendubot's overall score.
    """
    from dp_bringup.cli import main

    out = tmp_path / "quick"
    code = main(["robustness", "--robot", "acrobot,pendubot", "--quick", "--jobs", "2", "--quiet",
                 "-o", str(out)])
    assert code == 0
    doc = json.loads((out / "robustness.json").read_text())
    assert len(doc["trials"]) == 64 and not any("error" in r for r in doc["trials"])
    report = (out / "report.txt").read_text()
    for f in rb.FAMILIES:
        assert rb.FAMILY_TITLES[f] in report
    assert "overall (mean of the 7 families)" in report and (out / "figure.png").stat().st_size > 0
    assert "held at the first swing-up (no retry)" in report
    for r in doc["trials"]:        # a success with a retry is a success, not a first attempt
        assert r["first_attempt"] == (r["success"] and r["swing_ups"] == 1), r["name"]
        assert r["swing_ups"] >= 1 or not r["entered_box"], r["name"]
        fs = r["first_swing_up"]       # a first attempt is a first swing-up that ended in the hold
        if fs is None:                 # only a platform exception before it leaves none
            assert r["exception"] and r["swing_ups"] == 0 and not r["success"], r["name"]
            continue
        assert fs["start_s"] < fs["end_s"] <= r["final_t_s"], r["name"]
        assert not r["first_attempt"] or fs["ended"] == "HOLD", r["name"]
    for robot in ("acrobot", "pendubot"):
        s = doc["scores"][robot]
        assert s["overall"] == pytest.approx(np.mean([v["score"] for v in s["families"].values()]))
        assert s["families"]["model"]["successes"] >= {"acrobot": 12, "pendubot": 13}[robot]
    assert doc["scores"]["pendubot"]["overall"] >= 0.95
    # The startup identifies each delay trial's measurement delay exactly (decision 0026).
    delays = [r for r in doc["trials"] if r["family"] == "delay"]
    assert delays and all(r["startup"]["measurement_delay_samples"]
                          == r["perturbation"]["measurement_delay_steps"] for r in delays)
    # Same seed, same trial: a few re-run inline give identical records.
    specs = rb.make_specs(["acrobot", "pendubot"], list(rb.FAMILIES), True, 0)
    for i in (0, 20, 31, 45, 63):
        again = json.loads(json.dumps(rb.run_trial(specs[i]), default=float))
        assert _without_wall(again) == _without_wall(doc["trials"][i])


@pytest.mark.robustness_grid
@pytest.mark.closed_loop
def test_dask_local_cluster_gives_the_same_table_as_jobs(tmp_path):
    distributed = pytest.importorskip("distributed")
    kw = dict(families=["delay", "jitter"], quick=True, quiet=True)
    local = rb.run_robustness(["pendubot"], tmp_path / "jobs", jobs=2, **kw)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        remote = rb.run_robustness(["pendubot"], tmp_path / "dask", scheduler=cluster.scheduler_address, **kw)
    assert remote["table"] == local["table"]
    assert [_without_wall(r) for r in remote["results"]] == [_without_wall(r) for r in local["results"]]


@pytest.mark.unit
def test_cli_rejects_unknown_families_and_robots(tmp_path):
    from dp_bringup.cli import main

    with pytest.raises(SystemExit, match="unknown robustness family"):
        main(["robustness", "--robot", "acrobot", "--families", "model,nope", "-o", str(tmp_path)])
    with pytest.raises(SystemExit, match="unknown robot 'cartpole'"):
        main(["robustness", "--robot", "cartpole", "-o", str(tmp_path)])


@pytest.mark.unit
def test_cli_estimator_overrides_are_checked_and_reach_the_trial(tmp_path):
    from dp_bringup.cli import main

    with pytest.raises(SystemExit, match="--estimator.*kin_sigma_agex"):
        main(["robustness", "--robot", "acrobot", "--families", "none", "--estimator",
              '{"kin_sigma_agex": 0.001}', "-o", str(tmp_path)])
    with pytest.raises(SystemExit, match="--estimator"):
        main(["robustness", "--robot", "acrobot", "--families", "none", "--estimator", "{oops",
              "-o", str(tmp_path)])
    specs = rb.make_specs(["pendubot"], [], False, 0, 1, 7,
                          estimator_overrides={"kin_sigma_age_s": 0.0007})
    assert specs[0].estimator_overrides == {"kin_sigma_age_s": 0.0007}


@pytest.mark.unit
def test_monte_carlo_ablation_leaves_families_out_and_keeps_the_rest_of_each_draw():
    from dp_bringup.cli import main

    base = rb.make_specs(["acrobot", "pendubot"], [], False, 0, monte_carlo=10, mc_seed=3)
    abl = rb.make_specs(["acrobot", "pendubot"], [], False, 0, monte_carlo=10, mc_seed=3,
                        mc_nominal=("jitter", "model"))
    gone = {*rb.BASE_PARAMS, "friction", "jitter_scale", "jitter_start"}
    assert rb.nominal_knobs(("jitter", "model")) == gone
    assert rb.nominal_knobs(("delay",)) == {"measurement_delay_steps"}
    for b, a in zip(base, abl, strict=True):
        assert (a.index, a.robot, a.family, a.seed) == (b.index, b.robot, b.family, b.seed)
        assert a.perturbation == {k: v for k, v in b.perturbation.items() if k not in gone}
        plant, over = rb.plant_setup(a.perturbation, P)
        assert plant == P and "jitter_replay" not in over       # the plant's defaults
        assert over["velocity_lag_s"] == b.perturbation["velocity_lag_s"]
    with pytest.raises(ValueError, match=r"unknown family.*'jiter'"):
        rb.make_specs(["acrobot"], [], False, 0, monte_carlo=1, mc_nominal=("jiter",))
    with pytest.raises(SystemExit, match="give --monte-carlo N"):
        main(["robustness", "--robot", "acrobot", "--families", "delay", "--quick",
              "--mc-nominal", "jitter", "-o", "/nonexistent/never-written"])
