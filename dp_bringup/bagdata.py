"""Read a run's bag into arrays (``rosbags``, no rclpy): the input of reports and figures.

Times: ``*_t`` are header stamps (s, the sample time; in lock-step the simulated time), ``*_log``
the recorder's receive times (s, wall clock). ``/joint_states`` samples republished with the same
stamp (lock-step start-up) are kept once (the first receipt).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from dp_msgs_py import topics

_TS = get_typestore(Stores.ROS2_JAZZY)
_JOINTS = ("shoulder", "elbow")


class BagError(ValueError):
    """A bag is missing, unreadable or lacks what a report needs."""


@dataclass
class JointSeries:
    """One JointState topic: t (n,) s, log (n,) s (first receipt), position/velocity/effort (n, 2)
    (NaN if absent)."""

    t: np.ndarray
    log: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray
    log_last: np.ndarray          # receive time of the last copy of each stamp (republished samples)

    @classmethod
    def empty(cls) -> JointSeries:
        z = np.zeros(0)
        e = np.zeros((0, 2))
        return cls(z, z, e, e, e, z)

    def __len__(self) -> int:
        return len(self.t)


@dataclass
class RunData:
    path: Path
    joint_states: JointSeries
    state: JointSeries
    nmpc_command: JointSeries
    command: JointSeries
    diagnostics: dict[str, np.ndarray]
    safety: list[dict[str, Any]]
    events: list[dict[str, Any]]
    reference: dict[str, Any] | None
    reference_info: dict[str, Any]
    meta: dict[str, Any] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)


def _vec(values: Any, names: list[str]) -> np.ndarray:
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return np.full(2, np.nan)
    if names and list(names) != list(_JOINTS) and len(names) == a.size:
        a = a[[list(names).index(j) for j in _JOINTS]]
    return a.reshape(2)


def _series(rows: list[tuple[int, float, np.ndarray, np.ndarray, np.ndarray]], dedupe: bool) -> JointSeries:
    if not rows:
        return JointSeries.empty()
    rows.sort(key=lambda r: (r[0], r[1]))
    last_log: dict[int, float] = {}
    for r in rows:
        last_log[r[0]] = r[1]
    if dedupe:
        keep, last = [], None
        for r in rows:
            if r[0] != last:
                keep.append(r)
                last = r[0]
        rows = keep
    return JointSeries(np.array([r[0] for r in rows]) * 1e-9, np.array([r[1] for r in rows]),
                       np.array([r[2] for r in rows]), np.array([r[3] for r in rows]),
                       np.array([r[4] for r in rows]), np.array([last_log[r[0]] for r in rows]))


def _custom_meta(path: Path) -> dict[str, Any]:
    """The ``dp.run`` custom data of metadata.yaml (the run's options), or {}."""
    import yaml

    doc = yaml.safe_load((path / "metadata.yaml").read_text()) or {}
    custom = (doc.get("rosbag2_bagfile_information") or {}).get("custom_data") or {}
    return json.loads(custom["dp.run"]) if "dp.run" in custom else {}


def read_run(bag_dir: str | Path, progress: bool = False) -> RunData:
    """All topics of a ``dp-bringup`` bag as arrays. Raises ``BagError`` naming the problem."""
    path = Path(bag_dir)
    if not (path / "metadata.yaml").exists():
        raise BagError(f"{path}: not a closed rosbag2 bag (no metadata.yaml)")
    js: dict[str, list] = {t: [] for t in (topics.JOINT_STATES, topics.STATE, topics.NMPC_COMMAND,
                                           topics.COMMAND)}
    diag: list[list[float]] = []
    labels: list[str] | None = None
    safety: list[dict[str, Any]] = []
    events: list[dict[str, Any]] = []
    reference = None
    ref_info: dict[str, Any] = {}
    meta: dict[str, Any] = {}
    counts: dict[str, int] = {}
    try:
        with Reader(path) as reader:
            meta = _custom_meta(path)
            conns = list(reader.connections)
            total = sum(c.msgcount for c in conns)
            it = reader.messages(connections=conns)
            if progress and total > 50_000:
                from tqdm import tqdm

                it = tqdm(it, total=total, desc="reading bag", unit="msg", leave=False)
            for conn, log_ns, raw in it:
                counts[conn.topic] = counts.get(conn.topic, 0) + 1
                msg = _TS.deserialize_cdr(raw, conn.msgtype)
                if conn.topic in js:
                    ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                    names = list(msg.name)
                    js[conn.topic].append((ns, log_ns * 1e-9, _vec(msg.position, names),
                                           _vec(msg.velocity, names), _vec(msg.effort, names)))
                elif conn.topic == topics.NMPC_DIAGNOSTICS:
                    if labels is None and msg.layout.dim:
                        labels = msg.layout.dim[0].label.split(",")
                    diag.append(list(np.asarray(msg.data, dtype=float)) + [log_ns * 1e-9])
                elif conn.topic == topics.SAFETY_STATUS:
                    safety.append({**json.loads(msg.data), "_log": log_ns * 1e-9})
                elif conn.topic == topics.PLANT_EVENTS:
                    events.append(json.loads(msg.data))
                elif conn.topic == topics.REFERENCE_INFO:
                    ref_info = json.loads(msg.data)
                elif conn.topic == topics.REFERENCE:
                    pts = msg.points
                    X = np.array([list(p.positions) + list(p.velocities) for p in pts]).T
                    U = np.array([list(p.effort) for p in pts[:-1]]).T
                    tt = np.array([p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in pts])
                    reference = {"X": X, "U": U, "t": tt}
    except BagError:
        raise
    except Exception as e:  # noqa: BLE001 - rosbags raises many kinds for damaged storage
        raise BagError(f"{path}: cannot read bag: {type(e).__name__}: {e}") from None
    from dp_msgs_py.conversions import DIAGNOSTICS_FIELDS

    labels = labels or list(DIAGNOSTICS_FIELDS)
    d = np.array(diag) if diag else np.zeros((0, len(labels) + 1))
    diagnostics = {k: d[:, i] for i, k in enumerate(labels)}
    diagnostics["_log"] = d[:, -1]
    return RunData(path=path,
                   joint_states=_series(js[topics.JOINT_STATES], dedupe=True),
                   state=_series(js[topics.STATE], dedupe=True),
                   nmpc_command=_series(js[topics.NMPC_COMMAND], dedupe=False),
                   command=_series(js[topics.COMMAND], dedupe=False),
                   diagnostics=diagnostics, safety=safety, events=events, reference=reference,
                   reference_info=ref_info, meta=meta, counts=counts)
