"""Where the real CloudPendulum recordings are: one place for tests and benchmarks.

The recordings (``cell202/*.npz``, layout in ``dp_sysid/npz.py``) are not part of the project;
they live beside the checkout in ``../shared/data/cloudpendulum`` or wherever ``$DP_SHARED_DATA``
points (an empty folder there makes every data-dependent test skip, which CI checks).
"""

from __future__ import annotations

import os
from pathlib import Path

#: Environment variable naming the folder that holds ``cell202/`` (overrides the default).
DATA_ENV = "DP_SHARED_DATA"
#: ``<repo>/../shared/data/cloudpendulum`` of this checkout.
DEFAULT_DATA_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "cloudpendulum"


def data_dir() -> Path:
    """The recordings folder: ``$DP_SHARED_DATA`` if set and non-empty, else ``DEFAULT_DATA_DIR``."""
    env = os.environ.get(DATA_ENV, "").strip()
    return Path(env).expanduser() if env else DEFAULT_DATA_DIR


def cell_dir(cell: int = 202) -> Path:
    """The folder of one cell's recordings (it may be absent: see ``missing_reason``)."""
    return data_dir() / f"cell{int(cell)}"


def missing_reason(path: Path) -> str | None:
    """None if ``path`` (a folder of recordings) exists, else why not, naming the path and the variable."""
    if path.is_dir():
        return None
    env_set = bool(os.environ.get(DATA_ENV, "").strip())
    src = f"${DATA_ENV}" if env_set else f"the default; set ${DATA_ENV} to change it"
    return f"real CloudPendulum recordings not found at {path} (data folder from {src})"


__all__ = ["DATA_ENV", "DEFAULT_DATA_DIR", "cell_dir", "data_dir", "missing_reason"]
