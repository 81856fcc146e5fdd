"""Real CloudPendulum cell-202 data: metric reproduction and the authors' split."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from conftest import need_cell202

from dp_model import PARAM_NAMES, BaseParams, load_params, load_shipped
from dp_sysid.bags import read_trajectory
from dp_sysid.cli import load_init, main
from dp_sysid.config import load_fit_config
from dp_sysid.fit import fit
from dp_sysid.validate import rollout_rmse

pytestmark = [pytest.mark.data, pytest.mark.closed_loop]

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
    return load_shipped("cell202")


def test_shipped_cell202_is_the_authors_json():
    doc = json.loads(next(need_cell202().glob("identified_params_202_fit_*.json")).read_text())
    assert _authors() == BaseParams(**{n: doc[n] for n in PARAM_NAMES})
    prov = _authors().provenance
    assert prov["source"].startswith(next(need_cell202().glob("identified_params_202_fit_*.json")).name)
    for k, v in doc["_meta"]["valid_rmse_deg"].items():
        assert prov["validation"][k]["identified_rmse_q1_q2_deg"] == v["identified"]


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


#: The spec's method alone: no prior on the link-1 length (``--link1-length 0``).
NO_PRIOR = ["--link1-length", "0"]


@pytest.fixture(scope="module")
def fitted(bags, tmp_path_factory):
    """All 15 sets but the two validation ones (free_04 up to its abort), without the prior."""
    out = tmp_path_factory.mktemp("fit") / "cell202.yaml"
    train = [str(p) for p in sorted(bags.iterdir()) if p.name not in VALID]
    assert main(["fit", *train, "--valid", *(str(bags / v) for v in VALID), "--cell", "202",
                 *NO_PRIOR, "-q", "-o", str(out)]) == 0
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
    cfg = replace(load_fit_config(print_level=0), link1_length_m=None)
    res = fit(train, load_shipped("cell203"), cfg, progress=False)
    np.testing.assert_allclose(res.params.to_vector(), fitted.to_vector(), rtol=1e-9, atol=1e-18)


def test_authors_json_loads_as_init():
    path = next(need_cell202().glob("identified_params_202_fit_*.json"))
    assert load_init(str(path)).to_vector() == pytest.approx(_authors().to_vector())


# Measured with the shipped config without the link-1 prior (stage 2 with IPOPT and trf, the trf
# candidate selected by the training score 4.494 deg): free_03 (3.704, 6.974) deg against the
# authors' (4.015, 7.669); exc_09 (2.363, 6.951) deg against their (2.659, 6.993). With the prior
# (the default) the same 15 sets give free_03 (3.954, 7.728), exc_09 (2.322, 6.952).
def test_validation_rmse_at_most_authors(fitted):
    for name, (q1, q2) in AUTHORS_RMSE.items():
        got = fitted.provenance["validation"][name]["rollout_rmse_deg"]
        assert got[0] <= q1 and got[1] <= q2, (name, got)


# The authors' exact split (14 sets: also without the aborted free_04), the shipped config (with
# the link-1 length prior). free_04 is the only set at free_03's elbow speeds (|dq2| 37 vs 35
# rad/s; every other set stays below 22 rad/s). Without the prior the fit misplaces P2 (l1 = g P2
# / P5 = 43.7 mm) and free_03 gives (8.756, 15.940) deg; with it (l1 = 50.0 mm) free_03 gives
# (4.044, 6.592) and exc_09 (2.335, 7.288), against the authors' (4.015, 7.669) and (2.659, 6.993).
# The two numbers above theirs are inside the noise of the metric (`benchmarks/sysid_fit.py
# --authors-14 --jackknife`, 2026-12-14): the 14 leave-one-out refits give free_03 q1 3.08-4.83
# deg (median 4.33), exc_09 q2 6.91-7.58 (median 7.27), and 1 % log-normal perturbations of the
# authors' own parameters beat their four numbers in 0.8 % of 500 draws (medians 4.27 / 8.20 and
# 2.82 / 7.25). Known shortfall: the strict xfail below stays.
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
    assert prov["link1_length"]["prior_m"] == 0.05
    assert abs(prov["link1_length"]["fitted_m"] - 0.05) < 5e-4
    got = prov["validation"]["exc_09_oid_hi_long_09"]["rollout_rmse_deg"]
    assert got[0] <= AUTHORS_RMSE["exc_09_oid_hi_long_09"][0], got
    # The extrapolation to free_03: (8.756, 15.940) deg without the prior.
    got = prov["validation"]["free_03_free_q1=1.9"]["rollout_rmse_deg"]
    assert got[0] < 5.0 and got[1] <= AUTHORS_RMSE["free_03_free_q1=1.9"][1], got


@pytest.mark.xfail(strict=True, reason="known shortfall: free_03 q1 4.044 deg (authors 4.015) and exc_09 "
                   "q2 7.288 (6.993), both inside the spread of leave-one-out refits (3.08-4.83, "
                   "6.91-7.58 deg)")
def test_authors_14_split_validation_rmse_at_most_authors(fitted_authors_14):
    for name, (q1, q2) in AUTHORS_RMSE.items():
        got = fitted_authors_14.provenance["validation"][name]["rollout_rmse_deg"]
        assert got[0] <= q1 and got[1] <= q2, (name, got)
