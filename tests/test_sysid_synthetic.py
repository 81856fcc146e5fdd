"""Synthetic recovery: bags from SimPlant (noise, quantisation, jitter) with known parameters."""

from __future__ import annotations

import numpy as np
import pytest

from dp_model import load_shipped
from dp_sysid.bags import read_trajectory, write_trajectory
from dp_sysid.config import FitConfig, load_fit_config
from dp_sysid.excite import ExciteConfig, run_excitation
from dp_sysid.fit import fit
from dp_sysid.objective import link1_length_m
from dp_sysid.trajectory import SysidError

pytestmark = pytest.mark.closed_loop

pytest.importorskip("dp_hardware_bridge.sim_plant")

WELL_IDENTIFIED = ("P1", "P2", "P3", "P4", "P5", "P6", "b1", "cf2")


@pytest.fixture(scope="module")
def synthetic_bags(tmp_path_factory):
    true = load_shipped("cell203")
    out = tmp_path_factory.mktemp("synthetic")
    runs = [ExciteConfig(kind="free-swing", q1_0=q, duration_s=5.0, seed=i)
            for i, q in enumerate((0.8, 1.4, 2.0))]
    runs += [ExciteConfig(kind="multisine", duration_s=3.0, seed=7, candidates=4),
             ExciteConfig(kind="chirp", duration_s=3.0, seed=8)]
    bags = []
    for i, cfg in enumerate(runs):
        traj = run_excitation(cfg, true)
        bags.append(write_trajectory(out / f"run_{i}_{traj.meta['label']}", traj))
    return true, bags


def test_excitations_are_realistic(synthetic_bags):
    _, bags = synthetic_bags
    trajs = [read_trajectory(b) for b in bags]
    multisine = next(t for t in trajs if t.meta["label"] == "oid_multisine")
    assert np.abs(multisine.tau).max() <= 0.06 + 1e-12
    assert multisine.meta["design"]["log_det_fisher"] > -np.inf
    chirp = next(t for t in trajs if t.meta["label"] == "oid_chirp")
    assert np.abs(chirp.tau[:, 1]).max() > 0.05 and np.all(chirp.tau[:, 0] == 0)
    q = np.diff(trajs[0].q[:, 0])
    assert np.allclose(q / (2 * np.pi / 65536), np.round(q / (2 * np.pi / 65536)), atol=1e-3)


def test_recovers_well_identified_parameters(synthetic_bags):
    true, bags = synthetic_bags
    trajs = [read_trajectory(b) for b in bags]
    # The plant integrates the ODE with 5 RK4 substeps per 5 ms period; one RK4 step per measured
    # step biases b1 by ~4 % (numerical damping), 2.5-ms substeps make the fit model accurate enough.
    init = true.scaled(P1=1.1, P2=0.9, P3=1.1, P4=0.93, P5=1.08, P6=0.9, b1=1.5, cf2=0.7)
    cfg = FitConfig(refine_window_steps=0, max_iter=30, print_level=0, max_substep_s=0.0025)
    res = fit(trajs, init, cfg, progress=False)
    got, want = res.params.values(), true.values()
    errs = {n: abs(got[n] / want[n] - 1) for n in WELL_IDENTIFIED}
    assert max(errs.values()) < 0.03, str({n: round(e, 4) for n, e in errs.items()})
    assert res.fisher["normalized_condition_number"] > 1


def test_link_length_prior_binds_in_the_fit(synthetic_bags, tmp_path):
    true, bags = synthetic_bags
    trajs = [read_trajectory(b) for b in bags]
    l1_true = link1_length_m(true.to_vector())                    # 54.3 mm for cell 203
    init = true.scaled(P1=1.1, P2=0.9, P3=1.1, P4=0.93, P5=1.08, P6=0.9, b1=1.5, cf2=0.7)
    base = dict(refine_window_steps=0, max_iter=30, print_level=0, max_substep_s=0.0025)
    right = fit(trajs, init, FitConfig(**base, link1_length_m=l1_true), progress=False)
    got, want = right.params.values(), true.values()
    assert max(abs(got[n] / want[n] - 1) for n in WELL_IDENTIFIED) < 0.03
    assert abs(link1_length_m(right.params.to_vector()) - l1_true) < 3e-4
    # A prior much tighter than the data wins over them: the fit's l1 is the prior's.
    wrong = fit(trajs, init, FitConfig(**base, link1_length_m=0.050, link1_length_sd_m=1e-5),
                progress=False)
    assert abs(link1_length_m(wrong.params.to_vector()) - 0.050) < 5e-5
    assert FitConfig().link1_length_m is None and load_fit_config().link1_length_m == 0.05
    bad = tmp_path / "fit.yaml"
    bad.write_text("link1_length_m: -0.05\n")
    with pytest.raises(SysidError, match="link1_length_m"):
        load_fit_config(bad)
