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


# ----------------------------------------------------------------- closed-loop runs (ctrlrun_*.npz)

CTRLRUN_EFFORT_NOTE = ("joint_states effort of sample i = tau_hist[i-1], the torque commanded after "
                       "sample i-1 (the npz has no measured effort); 0 for sample 0")
RECORDED_STATE = "/recorded/state"   # the recorded controller's state estimate (x_meas_hist)
_CTRLRUN_FIELDS = ("n_act", "sample_time_hist", "q_hist", "dq_hw_hist", "tau_hist", "x_meas_hist")


def is_ctrlrun(path: str | Path) -> bool:
    """True for a closed-loop run archive (``sample_time_hist``, no ``manifest_json``)."""
    try:
        with np.load(path, allow_pickle=False) as d:
            return "sample_time_hist" in d.files and "manifest_json" not in d.files
    except (OSError, ValueError, zipfile.BadZipFile):   # load_archive reports the bad file
        return False


def load_ctrlrun(path: str | Path) -> tuple[Trajectory, np.ndarray, np.ndarray]:
    """A closed-loop run (layout in the data README) as (trajectory, effort (n, 2), x_recorded (n, 4)).

    Sample i (i < ``n_act``): t = ``sample_time_hist[i]``, q = ``q_hist[i+1]``, dq = ``dq_hw_hist[i]``,
    tau = ``tau_hist[i]`` (sent after sample i, applied during step i); effort[i] = tau_hist[i-1]
    (0 for i = 0); x_recorded = ``x_meas_hist[i]`` (the recorded controller's q and filtered dq).
    """
    path = Path(path)
    try:
        d = np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile) as e:
        raise SysidError(f"{path}: not a readable .npz: {e}") from None
    with d:
        missing = [f for f in _CTRLRUN_FIELDS if f not in d.files]
        if missing:
            raise SysidError(f"{path}: closed-loop run without field(s) {missing}")
        n = int(d["n_act"])
        arrays = {f: np.asarray(d[f]) for f in _CTRLRUN_FIELDS[1:]}
        scalars = {k: d[k].item() for k in d.files if d[k].ndim == 0 and k != "n_act"}
    need = {"sample_time_hist": n, "q_hist": n + 1, "dq_hw_hist": n, "tau_hist": n, "x_meas_hist": n}
    for f, m in need.items():
        if arrays[f].shape[0] < m:
            raise SysidError(f"{path}: field '{f}' has {arrays[f].shape[0]} rows, n_act = {n} needs {m}")
    t = arrays["sample_time_hist"][:n].astype(float)
    tau = arrays["tau_hist"][:n].astype(float)
    effort = np.vstack([np.zeros((1, 2)), tau[:-1]])
    meta = {"archive": path.stem, "key": "ctrlrun", "label": path.stem, "group": "closed_loop",
            "aborted": bool(scalars.get("aborted", False)), "name": bag_name(path.stem, "")[:-1],
            "effort": CTRLRUN_EFFORT_NOTE, "recorded_state_topic": RECORDED_STATE,
            **{k: (v if isinstance(v, (bool, int, float, str)) else str(v))
               for k, v in scalars.items() if k not in ("aborted",)}}
    traj = Trajectory(t, arrays["q_hist"][1:n + 1].astype(float),
                      arrays["dq_hw_hist"][:n].astype(float), tau, meta)
    return (check_trajectory(traj, f"{path}:ctrlrun"), effort,
            arrays["x_meas_hist"][:n].astype(float))


def write_ctrlrun_bag(bag_dir: str | Path, path: str | Path,
                      storage: str = "mcap") -> tuple[Path, Trajectory]:
    """Convert ``ctrlrun_*.npz`` at ``path`` into a rosbag2 bag: /joint_states (stamp =
    round(sample_time_hist * 1e9) ns, effort as in ``CTRLRUN_EFFORT_NOTE``), /command (tau_hist[i]
    at the same stamp), ``RECORDED_STATE`` (x_meas_hist[i] as position/velocity) and /sysid/info."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from dp_msgs_py import topics

    from .bags import _TYPESTORE, JOINT_STATE_TYPE, STRING_TYPE, SYSID_INFO, _joint_state

    traj, effort, x_rec = load_ctrlrun(path)
    bag_dir = Path(bag_dir)
    if bag_dir.exists():
        raise SysidError(f"{bag_dir}: output bag already exists")
    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
    stamps = np.round(traj.t * 1e9).astype(np.int64)
    ser = _TYPESTORE.serialize_cdr
    with Writer(bag_dir, version=9, storage_plugin=plugin) as w:
        c_js = w.add_connection(topics.JOINT_STATES, JOINT_STATE_TYPE, typestore=_TYPESTORE)
        c_cmd = w.add_connection(topics.COMMAND, JOINT_STATE_TYPE, typestore=_TYPESTORE)
        c_rec = w.add_connection(RECORDED_STATE, JOINT_STATE_TYPE, typestore=_TYPESTORE)
        c_info = w.add_connection(SYSID_INFO, STRING_TYPE, typestore=_TYPESTORE)
        String = _TYPESTORE.types[STRING_TYPE]
        w.write(c_info, int(stamps[0]), ser(String(data=json.dumps(traj.meta, sort_keys=True)),
                                            STRING_TYPE))
        for k, ns in enumerate(stamps.tolist()):
            w.write(c_js, ns, ser(_joint_state(ns, traj.q[k], traj.dq[k], effort[k]), JOINT_STATE_TYPE))
            w.write(c_cmd, ns, ser(_joint_state(ns, effort=traj.tau[k]), JOINT_STATE_TYPE))
            w.write(c_rec, ns, ser(_joint_state(ns, x_rec[k, :2], x_rec[k, 2:]), JOINT_STATE_TYPE))
        w.set_custom_data("sysid.effort", CTRLRUN_EFFORT_NOTE)
        for key in ("key", "label", "group", "aborted"):
            w.set_custom_data(f"sysid.{key}", str(traj.meta[key]))
    return bag_dir, traj
