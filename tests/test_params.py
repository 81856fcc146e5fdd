"""Parameter files: round trip, fingerprint, and every kind of bad file."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

import dp_model
from dp_model import BaseParams, ParamsError

pytestmark = pytest.mark.unit


def test_shipped_cell203_is_table_iii():
    p = dp_model.load_shipped()
    assert p.values() == {"P1": 6.50e-4, "P2": 1.75e-4, "P3": 1.84e-4, "P4": 9.07e-2, "P5": 3.16e-2,
                          "P6": 2.06e-4, "b1": 2.81e-4, "b2": 1.04e-6, "cf1": 1.72e-3, "cf2": 3.91e-3,
                          "d1": 0.0, "d2": 7.9e-7}
    assert p.provenance["cell"] == 203


def test_round_trip_identical_sha256(tmp_path: Path):
    p = dp_model.load_shipped()
    f1 = dp_model.save_params(tmp_path / "a.yaml", p, provenance={"bags": ["x.mcap"], "rmse": 0.1})
    q = dp_model.load_params(f1)
    assert q.sha256() == p.sha256() and q.values() == p.values()
    assert q.provenance["bags"] == ["x.mcap"] and q.provenance["cell"] == 203
    f2 = dp_model.save_params(tmp_path / "b.yaml", q)
    assert f2.read_text() == f1.read_text()
    # awkward floats survive too
    r = p.scaled(P1=1 + 1 / 3, b2=1 / 3)
    assert dp_model.load_params(dp_model.save_params(tmp_path / "c.yaml", r)).sha256() == r.sha256()
    assert r.sha256() != p.sha256()


def _good_doc(tmp_path: Path) -> dict:
    path = dp_model.save_params(tmp_path / "good.yaml", dp_model.load_shipped())
    return yaml.safe_load(path.read_text())


def _edit(field: str, value):
    def f(doc):
        doc["parameters"][field] = value
        return doc
    return f


def _delete(field: str):
    def f(doc):
        del doc["parameters"][field]
        return doc
    return f


def _tamper(doc):
    doc["sha256"] = "0" * 64
    return doc


def _fixed(doc):
    doc["fixed"]["eps"] = 0.1
    return doc


def _no_parameters(doc):
    del doc["parameters"]
    return doc


def _fixed_text(doc):
    doc["fixed"]["v0"] = "half"
    return doc


def _provenance_list(doc):
    doc["provenance"] = [1, 2]
    return doc


BAD_DOCS = {
    "missing field": (_delete("P3"), "P3"),
    "unknown field": (_edit("P7", 1.0), "P7"),
    "not finite nan": (_edit("P4", float("nan")), "P4"),
    "not finite inf": (_edit("cf2", float("inf")), "cf2"),
    "not a number": (_edit("P2", "heavy"), "P2"),
    "negative friction": (_edit("b1", -1e-4), "b1"),
    "negative drag": (_edit("d2", -1e-7), "d2"),
    "mass matrix not positive definite": (_edit("P3", 1e-3), "P3"),
    "negative inertia": (_edit("P6", -2e-4), "P6"),
    "tampered sha256": (_tamper, "sha256"),
    "tampered value": (_edit("P1", 6.51e-4), "sha256"),
    "fixed constant changed": (_fixed, "eps"),
    "fixed constant not a number": (_fixed_text, "v0"),
    "provenance not a mapping": (_provenance_list, "provenance"),
    "no parameters mapping": (_no_parameters, "parameters"),
}


@pytest.mark.parametrize("case", sorted(BAD_DOCS))
def test_bad_file_names_file_and_field(tmp_path: Path, case: str):
    edit, field = BAD_DOCS[case]
    doc = edit(_good_doc(tmp_path))
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    with pytest.raises(ParamsError) as e:
        dp_model.load_params(path)
    assert str(path) in str(e.value) and field in str(e.value), str(e.value)


def test_missing_file(tmp_path: Path):
    path = tmp_path / "nope.yaml"
    with pytest.raises(ParamsError, match="not found") as e:
        dp_model.load_params(path)
    assert str(path) in str(e.value)


def test_not_yaml(tmp_path: Path):
    path = tmp_path / "broken.yaml"
    path.write_text("parameters: {P1: [unclosed\n")
    with pytest.raises(ParamsError, match="YAML") as e:
        dp_model.load_params(path)
    assert str(path) in str(e.value)


def test_yaml_that_is_not_a_mapping(tmp_path: Path):
    path = tmp_path / "list.yaml"
    path.write_text("- 1\n- 2\n")
    with pytest.raises(ParamsError, match="parameters") as e:
        dp_model.load_params(path)
    assert str(path) in str(e.value)


def test_constructor_validates_too():
    good = dp_model.load_shipped().values()
    with pytest.raises(ParamsError, match="cf1"):
        BaseParams(**{**good, "cf1": -1.0})
    with pytest.raises(ParamsError, match="P6"):
        BaseParams(**{**good, "P6": 1e-6})         # det M < 0 at cos q2 = 1
