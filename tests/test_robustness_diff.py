"""dp-bringup robustness-diff: trial-by-trial pairing, the sign test against scipy, bad input."""

from __future__ import annotations

import json

import pytest
from scipy.stats import binomtest

from dp_bringup.cli import main as cli_main
from dp_bringup.robustness_diff import compare, load_trials, sign_test_p

pytestmark = pytest.mark.unit


def _trial(i: int, success: bool, first: bool, robot: str = "acrobot", pert: float = 1.0) -> dict:
    return {"robot": robot, "family": "monte_carlo", "name": f"{robot}/monte_carlo/{i}",
            "seed": 100 + i, "perturbation": {"P1": pert + i / 100}, "success": success,
            "first_attempt": first}


def _run(tmp_path, name: str, trials: list[dict]) -> str:
    d = tmp_path / name
    d.mkdir()
    (d / "robustness.json").write_text(json.dumps({"trials": trials}))
    return str(d)


@pytest.mark.parametrize("gained,lost", [(0, 0), (10, 2), (2, 10), (6, 2), (5, 5), (0, 7), (31, 12)])
def test_sign_test_matches_scipy_binomtest(gained, lost):
    expect = 1.0 if gained + lost == 0 else binomtest(gained, gained + lost, 0.5).pvalue
    assert sign_test_p(gained, lost) == pytest.approx(expect, rel=1e-12)


def test_pairs_trials_across_runs_and_counts_flips(tmp_path):
    # run 1: trial 0 gained, 1 lost, 2 and 3 unchanged; run 2 (another seed): 0 gained (first only)
    b1 = _run(tmp_path, "b1", [_trial(0, False, False), _trial(1, True, True), _trial(2, True, True),
                              _trial(3, False, False)])
    a1 = _run(tmp_path, "a1", [_trial(3, False, False), _trial(2, True, True), _trial(1, False, False),
                              _trial(0, True, True)])                  # another order: paired by key
    b2 = _run(tmp_path, "b2", [_trial(0, True, False, "pendubot")])
    a2 = _run(tmp_path, "a2", [_trial(0, True, True, "pendubot")])
    rows = {(r["robot"], r["metric"]): r for r in compare([b1, b2], [a1, a2])}
    r = rows[("acrobot", "success")]
    assert (r["trials"], r["before"], r["after"], r["gained"], r["lost"]) == (4, 2, 2, 1, 1)
    assert r["p"] == 1.0
    r = rows[("pendubot", "first_attempt")]
    assert (r["before"], r["after"], r["gained"], r["lost"]) == (0, 1, 1, 0)
    assert rows[("pendubot", "success")]["gained"] == 0


def test_refuses_runs_of_other_trials_naming_the_files(tmp_path):
    b = _run(tmp_path, "b", [_trial(0, True, True), _trial(1, True, True)])
    other = _run(tmp_path, "other", [_trial(0, True, True), _trial(1, True, True, pert=2.0)])
    with pytest.raises(ValueError, match=r"b / .*other: trial acrobot/monte_carlo/1 .*perturbations"):
        compare([b], [other])
    fewer = _run(tmp_path, "fewer", [_trial(0, True, True)])
    with pytest.raises(ValueError, match="not the same trials .1 in one run only"):
        compare([b], [fewer])
    with pytest.raises(ValueError, match="in pairs"):
        compare([b, b], [b])


def test_bad_files_name_the_file_and_field(tmp_path):
    with pytest.raises(ValueError, match="missing.*no such file"):
        load_trials(tmp_path / "missing")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="bad.json: not a readable"):
        load_trials(bad)
    empty = tmp_path / "empty.json"
    empty.write_text(json.dumps({"trials": []}))
    with pytest.raises(ValueError, match="empty.json: field 'trials'"):
        load_trials(empty)
    partial = tmp_path / "partial.json"
    t = _trial(0, True, True)
    del t["first_attempt"]
    partial.write_text(json.dumps({"trials": [t]}))
    with pytest.raises(ValueError, match=r"partial.json: trials\[0\] has no field 'first_attempt'"):
        load_trials(partial)


def test_the_command_prints_the_rows_and_exits_clearly_on_bad_input(tmp_path, capsys):
    b = _run(tmp_path, "b", [_trial(i, i < 3, i < 2) for i in range(6)])
    a = _run(tmp_path, "a", [_trial(i, i < 5, i < 5) for i in range(6)])
    assert cli_main(["robustness-diff", "--before", b, "--after", a, "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    first = next(r for r in rows if r["metric"] == "first_attempt")
    assert (first["before"], first["after"], first["gained"], first["lost"]) == (2, 5, 3, 0)
    assert first["p"] == pytest.approx(0.25)
    with pytest.raises(SystemExit, match="robustness-diff: .*no such file"):
        cli_main(["robustness-diff", "--before", b, "--after", str(tmp_path / "nope")])


def test_ablation_pairs_by_index_and_seed_and_checks_knobs_were_only_removed(tmp_path):
    def t(i: int, first: bool, pert: dict) -> dict:
        return {"index": i, "robot": "pendubot", "family": "monte_carlo", "seed": 7 + i,
                "name": f"pendubot/monte_carlo/{pert}", "perturbation": pert, "success": first,
                "first_attempt": first}
    full = [{"P1": 1.1, "jitter_scale": 0.9}, {"P1": 0.95, "jitter_scale": 1.2},
            {"P1": 1.0, "jitter_scale": 0.1}]
    b = _run(tmp_path, "full", [t(i, ok, p) for i, (ok, p) in
                                enumerate(zip((True, False, False), full, strict=True))])
    a = _run(tmp_path, "nojit", [t(i, ok, {"P1": p["P1"]}) for i, (ok, p) in
                                 enumerate(zip((True, True, False), full, strict=True))])
    with pytest.raises(ValueError, match="not the same trials"):     # names differ: not paired
        compare([b], [a])
    (r,) = [r for r in compare([b], [a], ablation=True) if r["metric"] == "first_attempt"]
    assert (r["trials"], r["before"], r["after"], r["gained"], r["lost"]) == (3, 1, 2, 1, 0)
    changed = _run(tmp_path, "changed", [t(0, True, {"P1": 1.2}), t(1, True, {"P1": 0.95}),
                                         t(2, False, {"P1": 1.0})])
    with pytest.raises(ValueError, match=r"trial 0 \(pendubot\) after is not the draw before"):
        compare([b], [changed], ablation=True)
    added = _run(tmp_path, "added", [t(0, True, {"P1": 1.1, "friction": 2.0}), t(1, True, {"P1": 0.95}),
                                     t(2, False, {"P1": 1.0})])
    with pytest.raises(ValueError, match="knobs left out"):
        compare([b], [added], ablation=True)
    assert cli_main(["robustness-diff", "--before", b, "--after", a, "--ablation"]) == 0
