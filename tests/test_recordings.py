"""Where the recordings are (dp_sysid.recordings): $DP_SHARED_DATA or ../shared beside the checkout."""

from __future__ import annotations

from pathlib import Path

import pytest

from dp_sysid import recordings

pytestmark = pytest.mark.unit


def test_default_is_shared_beside_the_checkout(monkeypatch):
    monkeypatch.delenv(recordings.DATA_ENV, raising=False)
    repo = Path(__file__).resolve().parents[1]
    assert recordings.data_dir() == repo.parent / "shared" / "data" / "cloudpendulum"
    assert recordings.cell_dir(202) == recordings.data_dir() / "cell202"


def test_env_overrides_and_missing_folder_names_path_and_variable(monkeypatch, tmp_path):
    monkeypatch.setenv(recordings.DATA_ENV, str(tmp_path))
    assert recordings.cell_dir(202) == tmp_path / "cell202"
    reason = recordings.missing_reason(recordings.cell_dir(202))
    assert reason is not None and str(tmp_path / "cell202") in reason and "$DP_SHARED_DATA" in reason
    (tmp_path / "cell202").mkdir()
    assert recordings.missing_reason(recordings.cell_dir(202)) is None
    monkeypatch.setenv(recordings.DATA_ENV, "  ")                 # blank: the default
    assert recordings.data_dir() == recordings.DEFAULT_DATA_DIR
