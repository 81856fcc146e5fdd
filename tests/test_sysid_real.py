"""Real CloudPendulum cell-202 data: metric reproduction and the authors' split."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import need_cell202

from dp_model import PARAM_NAMES, BaseParams, load_params, load_shipped
from dp_sysid.bags import read_trajectory
from dp_sysid.cli import load_init, main
from dp_sysid.config import load_fit_config
from dp_sysid.fit import fit
from dp_sysid.validate import rollout_rmse

ARCHIVE = "system_id_data_202_20260720-022553"
VALID = ("free_03_free_q1=1.9", "exc_09_oid_hi_long_09")
ABORTED = "free_04_free_q1=2.4"
AUTHORS_RMSE = {"free_03_free_q1=1.9": (4.015, 7.669), "exc_09_oid_hi_long_09": (2.659, 6.993)}


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    cell = need_cell202()
    out = tmp_path_factory.mktemp("cell202")
    assert main(["import-npz", str(cell / f"{ARCHIVE}.npz"), str(cell / f"{ARCHIVE}_hi.npz"),
                 "-o", str(out)]) == 0
    return out


def _authors() -> BaseParams:
    doc = json.loads(next(need_cell202().glob("identified_params_202_fit_*.json")).read_text())
    return BaseParams(**{n: doc[n] for n in PARAM_NAMES})


def test_import_layout(bags):
    names = sorted(p.name for p in bags.iterdir())
    assert len(names) == 17 and "free_03_free_q1=1.9" in names and "exc_00_oid_train" in names
    aborted = read_trajectory(bags / "free_04_free_q1=2.4")
    assert aborted.aborted and aborted.n_samples == 94


def test_metric_reproduces_authors_numbers(bags):
    p = _authors()
    for name, want in AUTHORS_RMSE.items():
        got, _ = rollout_rmse(read_trajectory(bags / name), p)
        assert got == pytest.approx(want, abs=6e-4), name


@pytest.fixture(scope="module")
def fitted(bags, tmp_path_factory):
    out = tmp_path_factory.mktemp("fit") / "cell202.yaml"
    train = [str(p) for p in sorted(bags.iterdir()) if p.name not in VALID]
    assert main(["fit", *train, "--valid", *(str(bags / v) for v in VALID), "--cell", "202",
                 "-q", "-o", str(out)]) == 0
    return load_params(out)


def test_fit_provenance_and_beats_nominal(fitted):
    prov = fitted.provenance
    assert prov["n_transitions_fitted"] > 7000 and "free_04_free_q1=2.4" in prov["aborted_bags"]
    assert len(prov["split"]["train"]) == 15 and not set(VALID) & set(prov["split"]["train"])
    assert prov["fisher"]["normalized_condition_number"] > 1
    sel = prov["selection"]
    assert sel["criterion"] == "train_rollout" and "validation data not used" in sel["rule"]
    assert set(prov["train_rollout_rmse_deg"]) == set(prov["split"]["train"])
    nominal = {"free_03_free_q1=1.9": (4.897, 9.722), "exc_09_oid_hi_long_09": (3.011, 7.339)}
    for name, (q1, q2) in nominal.items():
        got = prov["validation"][name]["rollout_rmse_deg"]
        assert got[0] < q1 and got[1] < q2, (name, got)


def test_fit_does_not_depend_on_validation_bags(bags, fitted):
    """The same training bags without --valid give the same parameters (validation only reported)."""
    train = [read_trajectory(p) for p in sorted(bags.iterdir()) if p.name not in VALID]
    res = fit(train, load_shipped("cell203"), load_fit_config(print_level=0), progress=False)
    np.testing.assert_allclose(res.params.to_vector(), fitted.to_vector(), rtol=1e-9, atol=1e-18)


def test_authors_json_loads_as_init():
    path = next(need_cell202().glob("identified_params_202_fit_*.json"))
    assert load_init(str(path)).to_vector() == pytest.approx(_authors().to_vector())


# Measured with the shipped config (dp_sysid/config/fit.yaml; stage 2 with IPOPT and trf, the trf
# candidate selected by the training score 4.494 deg): free_03 (3.704, 6.974) deg against the
# authors' (4.015, 7.669); exc_09 (2.363, 6.951) deg against their (2.659, 6.993).
def test_validation_rmse_at_most_authors(fitted):
    for name, (q1, q2) in AUTHORS_RMSE.items():
        got = fitted.provenance["validation"][name]["rollout_rmse_deg"]
        assert got[0] <= q1 and got[1] <= q2, (name, got)


# The authors' exact split (14 sets: also without the aborted free_04). Measured with the shipped
# config: stage 1 stalls at its 100-iteration limit (the cost no longer decreases: 18.8615 after
# 100 or 400 iterations; four perturbed starts reach the same minimum), the IPOPT stage-2
# candidate is selected (training score 4.606 deg; trf 4.615) and free_03 gives (8.756, 15.940)
# deg, exc_09 (2.189, 7.294). Cause: free_04 is the only training set reaching the elbow speeds of
# free_03 (|dq2| 37 vs 35 rad/s; every other set stays below 22 rad/s); without it the friction
# and coupling-inertia terms are extrapolated (the 14-set fit also predicts free_04 itself with
# (8.2, 23.5) deg, like the authors' parameters (7.6, 23.5)). Known defect, not fixed yet.
@pytest.fixture(scope="module")
def fitted_authors_14(bags, tmp_path_factory):
    out = tmp_path_factory.mktemp("fit14") / "cell202.yaml"
    train = [str(p) for p in sorted(bags.iterdir()) if p.name not in (*VALID, ABORTED)]
    assert main(["fit", *train, "--valid", *(str(bags / v) for v in VALID), "--cell", "202",
                 "-q", "-o", str(out)]) == 0
    return load_params(out)


def test_authors_14_split_fit(fitted_authors_14):
    prov = fitted_authors_14.provenance
    assert len(prov["split"]["train"]) == 14 and ABORTED not in prov["split"]["train"]
    assert not set(VALID) & set(prov["split"]["train"])
    assert prov["selection"]["criterion"] == "train_rollout"
    got = prov["validation"]["exc_09_oid_hi_long_09"]["rollout_rmse_deg"]
    assert got[0] <= AUTHORS_RMSE["exc_09_oid_hi_long_09"][0], got


@pytest.mark.xfail(strict=True, reason="known defect: without free_04 (the only training set at "
                   "free_03's elbow speeds) the fit extrapolates badly to free_03")
def test_authors_14_split_validation_rmse_at_most_authors(fitted_authors_14):
    for name, (q1, q2) in AUTHORS_RMSE.items():
        got = fitted_authors_14.provenance["validation"][name]["rollout_rmse_deg"]
        assert got[0] <= q1 and got[1] <= q2, (name, got)
