"""CloudPendulum identification archives (.npz, layout in shared/data/cloudpendulum/README.md)."""

from __future__ import annotations

import json
import re
import zipfile
from pathlib import Path

import numpy as np

from .trajectory import SysidError, Trajectory, check_trajectory


def load_archive(path: str | Path) -> list[Trajectory]:
    """All trajectories of an archive: manifest order; elbow-driven (shoulder torque 0).

    Uses the measured steps ``{key}_dt`` (t rebuilt as t[0] + cumsum(dt)).
    """
    path = Path(path)
    try:
        data = np.load(path, allow_pickle=False)
        manifest = json.loads(str(data["manifest_json"]))
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as e:
        raise SysidError(f"{path}: not a CloudPendulum archive with 'manifest_json': {e}") from None
    out = []
    for entry in manifest:
        key = entry["key"]
        try:
            t, q, dq, u = (np.asarray(data[f"{key}_{f}"], dtype=float) for f in ("t", "q", "dq", "u"))
            dt = np.asarray(data[f"{key}_dt"], dtype=float) if f"{key}_dt" in data else np.diff(t)
        except KeyError as e:
            raise SysidError(f"{path}: field {e} of trajectory '{key}' is missing") from None
        if dt.shape != (t.size - 1,):
            raise SysidError(f"{path}: field '{key}_dt' has shape {dt.shape}, expected ({t.size - 1},)")
        t = t[0] + np.concatenate([[0.0], np.cumsum(dt)])
        tau = np.stack([np.zeros_like(u), u], axis=1)
        meta = {"archive": path.stem, "key": key, "label": entry.get("label", key),
                "group": entry.get("group", ""), "aborted": bool(entry.get("aborted", False)),
                "name": bag_name(key, entry.get("label", key))}
        out.append(check_trajectory(Trajectory(t, q, dq, tau, meta), f"{path}:{key}"))
    return out


def bag_name(key: str, label: str) -> str:
    """Folder name ``{key}_{label}`` with path-unsafe characters replaced."""
    return re.sub(r"[^A-Za-z0-9_.=+-]", "_", f"{key}_{label}")
