"""``dp-bringup benchmark``: protocols, cells, and a short run whose score is recomputed."""

from __future__ import annotations

import json
import math
import platform
import shlex

import numpy as np
import pytest

import dp_model
from dp_bringup import benchmark as bm
from dp_bringup.cli import main as cli_main
from dp_hardware_bridge.sim_plant import parse_disturbances


@pytest.mark.unit
def test_default_protocol_schedule():
    prot = bm.load_protocol("default")
    for seed in range(20):
        d = bm.make_disturbances(prot, 300.0, "pendubot", np.random.SeedSequence(seed))
        parse_disturbances(json.dumps(d))                      # valid for the plant
        t = np.array([e["t"] for e in d])
        assert len(d) == 10 and np.all(np.diff(t) >= 15.0 - 1e-9) and t[0] >= 15.0 and t[-1] < 300.0
        for e in d:
            if e["kind"] == "reset":
                assert all(-math.pi <= v < math.pi for v in e["state"][:2]) and e["state"][2:] == [0, 0]
                assert e["hold_s"] == 1.0
            elif e["kind"] == "push":
                assert sum(v != 0 for v in e["dq"]) <= 1 and max(abs(v) for v in e["dq"]) <= 3.0
            else:
                assert e["joint"] == 1 and abs(e["torque_nm"]) == 0.015 and e["duration_s"] == 0.1
    kinds = {e["kind"] for s in range(20) for e in bm.make_disturbances(prot, 300, "acrobot",
                                                                           np.random.SeedSequence(s))}
    assert kinds == {"reset", "push", "pulse"}
    a = bm.make_disturbances(prot, 300.0, "pendubot", np.random.SeedSequence(3))
    assert a == bm.make_disturbances(prot, 300.0, "pendubot", np.random.SeedSequence(3))
    assert len(bm.make_disturbances(prot, 60.0, "pendubot", np.random.SeedSequence(3))) == 2


@pytest.mark.unit
def test_aio3_protocol_scaled():
    prot = bm.load_protocol("aio3")
    d60 = bm.make_disturbances(prot, 60.0, "acrobot", np.random.SeedSequence(0))
    d300 = bm.make_disturbances(prot, 300.0, "acrobot", np.random.SeedSequence(0))
    assert len(d60) == 15 and len(d300) == 75
    assert all(e["kind"] == "reset" and e["hold_s"] == 0.2 for e in d300)
    t = np.array([e["t"] for e in d60])
    assert np.all(np.abs(t - 3.75 * np.arange(1, 16)) <= 1.0 + 1e-9)


@pytest.mark.unit
def test_cells():
    cells = bm.load_cells()
    assert sorted(cells) == [201, 202, 203, 204]
    p203 = bm.cell_params(203, cells[203])
    assert p203 == dp_model.load_shipped()
    p201 = bm.cell_params(201, cells[201])
    assert p201.P1 == pytest.approx(1.1 * p203.P1) and p201.P4 == pytest.approx(0.9 * p203.P4)
    assert p201.cf2 == pytest.approx(2 * p203.cf2)
    p204 = bm.cell_params(204, cells[204])
    assert p204.P6 == pytest.approx(0.9 * p203.P6) and p204.P5 == pytest.approx(1.1 * p203.P5)


@pytest.mark.unit
def test_cell202_is_the_shipped_authors_fit_and_needs_no_shared_data(monkeypatch, tmp_path):
    monkeypatch.setattr(bm, "REPO_ROOT", tmp_path / "repo")    # nothing beside the package
    p202 = bm.cell_params(202, bm.load_cells()[202])
    assert p202 == dp_model.load_shipped("cell202")
    assert p202.P1 == 0.0007466478088077695 and p202.d2 == 1.1266104422919006e-08   # the JSON's values
    assert p202.provenance["repository"] == "Sichen-L/cloudpendulum"


@pytest.mark.unit
def test_cell_with_missing_params_file_is_unavailable(monkeypatch, tmp_path):
    monkeypatch.setattr(bm, "REPO_ROOT", tmp_path / "repo")
    with pytest.raises(bm.CellUnavailable, match="not found"):
        bm.cell_params(205, {"params": "no/such/fit.json"})


@pytest.mark.unit
def test_uptime_and_recovery_on_synthetic_data():
    t = np.arange(0, 10, 0.01)
    q = np.zeros((t.size, 2))
    q[(t >= 2) & (t < 5), 0] = math.pi + 0.1
    q[(t >= 7), 0] = -math.pi + 0.15        # wrapped: upright too
    assert bm.uptime_s(t, q, 0.01) == pytest.approx(3.0 + 3.0, abs=1e-9)
    up = bm.upright_mask(q)
    ev = [{"kind": "disturbance", "type": "reset", "t": 5.0, "t_applied": 5.0, "hold_s": 1.0}]
    r = bm.recovery_times(t, up, ev, 10.0)
    assert r[0]["recovery_s"] == pytest.approx(1.0) and r[0]["was_upright"]


@pytest.mark.unit
def test_table_counts_a_trial_that_raised():
    """A trial whose controller raised is not scored, and the table says so (not 'FAILED 0')."""
    ok = {"name": "acrobot_204_1", "robot": "acrobot", "cell": 204, "uptime_s": 150.0,
          "uptime_fraction": 0.5, "recoveries": [], "exception": None, "max_abs_dq_rad_s": 30.0,
          "max_abs_u_nm": 0.14, "max_abs_u_passive_nm": 0.0, "adaptations": []}
    bad = {"name": "acrobot_204_0", "robot": "acrobot", "cell": 204, "error": "RuntimeError: x"}
    s = bm.summarise([ok, bad], 300.0)
    assert s["trials"] == 1 and len(s["errors"]) == 1 and s["uptime_s_mean"] == 150.0
    table = bm.format_table({"acrobot": s}, [204], "default", 300.0)
    line = next(ln for ln in table.splitlines() if ln.startswith("Trials that raised"))
    assert line.split()[-1] == "1"


def _independent_uptime(npz) -> float:
    """Uptime recomputed from the recorded measured positions (no benchmark code)."""
    t, q = npz["t"], npz["q_meas"]
    dt = np.append(np.diff(t), float(npz["period_s"]))
    d1 = np.angle(np.exp(1j * (q[:, 0] - np.pi)))
    d2 = np.angle(np.exp(1j * q[:, 1]))
    return float(dt[(np.abs(d1) < 0.2) & (np.abs(d2) < 0.2)].sum())


@pytest.mark.closed_loop
def test_benchmark_cli_60s_one_trial(tmp_path):
    out = tmp_path / "bench"
    rc = cli_main(["benchmark", "--robot", "pendubot", "--cells", "203", "--trials", "1",
                   "--duration", "60", "--jobs", "1", "--seed", "1", "-o", str(out), "--quiet",
                   "--recovery", '{"hold_stuck_s": 0.0}'])   # the pendubot's own value: no change
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    (trial,) = s["trials"]
    with np.load(out / "trials" / "pendubot_203_0.npz") as z:
        assert z["t"][-1] == pytest.approx(60.0 - 0.0025)
        assert trial["uptime_s"] == pytest.approx(_independent_uptime(z), abs=1e-9)
        # the controller's mode is recorded per sample: 0 swing-up, 1 hold, (2 brake), 3 identify
        # (the cell is identified before the first swing-up)
        assert set(np.unique(z["mode"])) <= {0, 1, 2, 3} and z["mode"][0] == 3 and 0 in z["mode"]
    assert trial["uptime_fraction"] == pytest.approx(trial["uptime_s"] / 60.0)
    # a 60-s trial: its first minute is all of it
    assert trial["uptime_first_60_s"] == pytest.approx(trial["uptime_s"])
    first = s["robots"]["pendubot"]["cell_first_60_s_fraction_mean"]["203"]
    assert first == pytest.approx(trial["uptime_s"] / 60.0)
    assert s["uptime_s_mean"] == pytest.approx(trial["uptime_s"])
    assert trial["exception"] is None and trial["max_abs_u_passive_nm"] == 0.0
    assert trial["uptime_s"] > 30.0
    meta = json.loads((out / "trials" / "pendubot_203_0.json").read_text())
    assert meta["adaptations"][0]["kind"] == "startup"
    assert "SWING_UP" in {tr["to"] for tr in meta["transitions"]}
    # Online identification is on by default and its records are kept per trial
    # (tests/test_adapt.py checks what it does on the other cells).
    assert s["adaptation"]["enabled"] is True and "--adapt" in s["command"]
    args = shlex.split(s["command"])               # the printed command reproduces the run
    assert json.loads(args[args.index("--recovery") + 1]) == {"hold_stuck_s": 0.0}
    assert isinstance(meta["adaptations"], list) and "adaptations" in trial
    report = (out / "report.txt").read_text()
    assert report.startswith("Simulated benchmark") and "Cell 203 first 60 s, mean" in report
    # the host's share of the CPU while it ran is reported beside the wall time (Linux)
    assert s["host_steal_fraction"] is None or 0.0 <= s["host_steal_fraction"] <= 1.0
    assert "host steal" in report
    assert (out / "figure.png").stat().st_size > 0


def _burn(stop) -> None:  # noqa: ANN001 - a multiprocessing Event
    x = 0
    while not stop.is_set():
        x = (x * 1103515245 + 12345) % 2147483648


@pytest.mark.closed_loop
def test_adaptive_trial_is_the_same_on_a_loaded_machine(tmp_path):
    """Same seed, same trial: the adoption waits for the work's modelled compute time, not a
    clock reading, so two CPU-bound processes beside the second run change nothing.  Without the
    startup identification, so that the online one has failed swing-ups to adopt a model for."""
    import multiprocessing as mp

    spec = dict(robot="acrobot", cell=201, trial=0, duration_s=60.0, protocol=bm.load_protocol("default"),
                seed=0, cell_spec=bm.load_cells()[201], adaptation={"enabled": True}, startup=False)
    first = bm.run_trial(bm.TrialSpec(out_dir=str(tmp_path / "a"), **spec))
    ctx = mp.get_context("spawn")
    stop = ctx.Event()
    burners = [ctx.Process(target=_burn, args=(stop,)) for _ in range(2)]
    for b in burners:
        b.start()
    try:
        second = bm.run_trial(bm.TrialSpec(out_dir=str(tmp_path / "b"), **spec))
    finally:
        stop.set()
        for b in burners:
            b.join()

    def adoptions(r: dict) -> list[tuple]:
        return [(a["t_launch"], a["t_ready"], a.get("alternatives_t_ready")) for a in r["adaptations"]
                if a.get("adopted")]

    assert adoptions(first), "no identification was adopted: the check would be empty"
    assert adoptions(second) == adoptions(first)
    assert second["uptime_s"] == first["uptime_s"] and second["swing_ups"] == first["swing_ups"]
    a, b = np.load(first["npz"]), np.load(second["npz"])
    np.testing.assert_array_equal(a["x_true"], b["x_true"])
    np.testing.assert_array_equal(a["u"], b["u"])


@pytest.mark.unit
def test_provenance_names_commit_config_and_seed():
    from dp_bringup.provenance import config_sha256, controller_configs, git_commit, provenance

    a = controller_configs("pendubot")
    assert config_sha256(a) == config_sha256(controller_configs("pendubot"))          # stable
    assert config_sha256(a) != config_sha256(controller_configs("pendubot", recovery={"settle_time_s": 1.0}))
    assert config_sha256({"x": 1, "y": [1, 2]}) == config_sha256({"y": (1, 2), "x": 1})   # key order free
    p = provenance(a, 7)
    assert p["seed"] == 7 and p["git_commit"] == git_commit() and len(p["config_sha256"]) == 64
    assert p["git_commit"] == "unknown" or len(p["git_commit"].split("+")[0]) == 40
    m = p["machine"]                    # results are reproducible per CPU feature set: name it
    assert m["arch"] == platform.machine() and m["cpu"] and m["simd"]
