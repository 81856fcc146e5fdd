"""Jackknife standard errors of the fit and rollout RMSE under parameter perturbations."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dp_model import PARAM_NAMES, BaseParams, load_params, load_shipped, save_params
from dp_sysid.bags import read_trajectory, write_trajectory
from dp_sysid.cli import main
from dp_sysid.config import FitConfig
from dp_sysid.excite import ExciteConfig, run_excitation
from dp_sysid.fit import fit
from dp_sysid.trajectory import SysidError
from dp_sysid.uncertainty import jackknife_se, perturbed_params, perturbed_rollout_rmse
from dp_sysid.validate import rollout_rmse

pytest.importorskip("dp_hardware_bridge.sim_plant")

#: The CLI's fit config for these bags (stage 1 only, few iterations: the test is about the
#: jackknife's bookkeeping, not the fit's accuracy).
CONFIG = {"refine_window_steps": 0, "max_iter": 12, "print_level": 0}


@pytest.mark.unit
def test_jackknife_se_of_the_mean_is_its_classical_standard_error():
    x = np.random.default_rng(4).normal(size=(9, 3)) * [1.0, 10.0, 0.1]
    loo = np.array([np.delete(x, i, axis=0).mean(axis=0) for i in range(len(x))])
    np.testing.assert_allclose(jackknife_se(loo), x.std(axis=0, ddof=1) / np.sqrt(len(x)), rtol=1e-12)
    with pytest.raises(SysidError, match="at least 2"):
        jackknife_se(loo[:1])


@pytest.fixture(scope="module")
def free_swing_bags(tmp_path_factory):
    true = load_shipped("cell203")
    out = tmp_path_factory.mktemp("jackknife")
    bags = []
    for i, q in enumerate((0.9, 1.5, 2.1, 1.2)):                  # the last one: validation
        traj = run_excitation(ExciteConfig(kind="free-swing", q1_0=q, duration_s=2.0, seed=i), true)
        bags.append(write_trajectory(out / f"free_{i}", traj))
    cfg_file = out / "fit.yaml"
    cfg_file.write_text("".join(f"{k}: {v}\n" for k, v in CONFIG.items()))
    return bags, cfg_file


@pytest.mark.closed_loop
def test_fit_jackknife_refits_equal_direct_fits_without_each_bag(free_swing_bags, tmp_path):
    bags, cfg_file = free_swing_bags
    out = tmp_path / "p.yaml"
    # All four bags given for training, one of them also for validation: that one is held out.
    assert main(["fit", *map(str, bags), "--valid", str(bags[3]), "--config", str(cfg_file),
                 "--jackknife", "--jobs", "2", "-q", "-o", str(out)]) == 0
    prov = load_params(out).provenance
    jk = prov["jackknife"]
    trajs = [read_trajectory(b) for b in bags[:3]]
    valid = read_trajectory(bags[3])
    assert prov["split"] == {"train": [t.name for t in trajs], "valid": [valid.name]}
    assert jk["n"] == 3 and jk["left_out"] == [t.name for t in trajs]
    refits = np.array([[r[n] for n in PARAM_NAMES] for r in jk["refits"]])
    for i, r in enumerate(jk["refits"]):
        # Independent of the child processes: the same fit, in this process, of the other bags.
        direct = fit([t for k, t in enumerate(trajs) if k != i], load_shipped("cell203"),
                     FitConfig(**CONFIG), progress=False).params.to_vector()
        assert r["left_out"] == trajs[i].name
        np.testing.assert_allclose(refits[i], direct, rtol=1e-9, atol=1e-18)
    n = len(refits)
    se = np.sqrt((n - 1) / n * ((refits - refits.mean(axis=0)) ** 2).sum(axis=0))
    np.testing.assert_allclose([jk["se"][k] for k in PARAM_NAMES], se, rtol=1e-12, atol=1e-30)
    est = load_params(out).values()
    assert jk["relative_se"]["P4"] == pytest.approx(jk["se"]["P4"] / est["P4"])
    spread = jk["validation_rollout_rmse_deg"][valid.name]
    want = [rollout_rmse(valid, BaseParams.from_vector(p))[0] for p in refits]
    np.testing.assert_allclose(spread["rollout_rmse_deg"], want, rtol=1e-12)
    assert spread["p10"][0] <= spread["p50"][0] <= spread["p90"][0]


@pytest.mark.unit
def test_fit_bad_jackknife_and_split_arguments_write_nothing(free_swing_bags, tmp_path, capsys):
    bags, cfg_file = free_swing_bags
    out = tmp_path / "p.yaml"
    assert main(["fit", *map(str, bags[:2]), "--config", str(cfg_file), "--jackknife", "-q",
                 "-o", str(out)]) == 2
    assert "--jackknife needs at least 3 training bags" in capsys.readouterr().err
    assert not out.exists()
    assert main(["fit", str(bags[0]), "--valid", str(bags[0]), "--config", str(cfg_file), "-q",
                 "-o", str(out)]) == 2
    assert "every bag given is also a --valid bag" in capsys.readouterr().err and not out.exists()
    assert main(["fit", *map(str, bags), "--config", str(cfg_file), "--jackknife", "--jobs", "0",
                 "-q", "-o", str(out)]) == 2
    assert "--jobs must be >= 1" in capsys.readouterr().err and not out.exists()


@pytest.mark.unit
def test_perturbed_rollout_rmse_recomputed_draw_by_draw(free_swing_bags):
    bags, _ = free_swing_bags
    traj = read_trajectory(bags[1])
    p = load_shipped("cell203")
    base = rollout_rmse(traj, p)[0]
    np.testing.assert_allclose(perturbed_rollout_rmse([traj], p, 0.0, 3)[:, 0], [base] * 3, rtol=1e-12)
    got = perturbed_rollout_rmse([traj], p, 0.01, 4, seed=3)[:, 0]
    z = np.random.default_rng(3).normal(0.0, 0.01, (4, len(PARAM_NAMES)))
    for k in range(4):
        want = rollout_rmse(traj, BaseParams.from_vector(p.to_vector() * np.exp(z[k])))[0]
        np.testing.assert_allclose(got[k], want, rtol=1e-12)
    assert not np.allclose(got, base)
    for bad in (-0.1, float("nan")):
        with pytest.raises(SysidError, match="spread"):
            perturbed_params(p, bad, 3)
    with pytest.raises(SysidError, match="draws"):
        perturbed_params(p, 0.01, 0)


@pytest.mark.unit
def test_validate_perturb_json_and_bad_spread(free_swing_bags, tmp_path, capsys):
    bags, _ = free_swing_bags
    pfile = tmp_path / "p.yaml"
    save_params(pfile, load_shipped("cell203"), {"note": "test"})
    capsys.readouterr()
    assert main(["validate", str(pfile), str(bags[2]), "--json", "--perturb", "0.01",
                 "--draws", "5"]) == 0
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    m = doc["rollout_rmse_perturbed_deg"]
    assert m["spread"] == 0.01 and m["draws"] == 5
    vals = perturbed_rollout_rmse([read_trajectory(bags[2])], load_shipped("cell203"), 0.01, 5)[:, 0]
    np.testing.assert_allclose(m["p50"], np.percentile(vals, 50, axis=0), rtol=1e-12)
    assert m["p10"][1] <= m["p50"][1] <= m["p90"][1]
    assert main(["validate", str(pfile), str(bags[2]), "--perturb", "-1"]) == 2
    assert "spread must be a finite number >= 0" in capsys.readouterr().err
