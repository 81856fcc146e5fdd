"""Disturbance kinds of the simulated cell: one class per kind, one registry (no rclpy).

A kind is a frozen dataclass registered with ``@register``; ``SimPlant``, ``dp-bringup sim``
(``--disturbance``), the benchmark's organizer protocols and the run report use only the
registry, so a new kind is one class here (or anywhere, registered before use).  A kind knows:

* **parse**: its JSON form ``{"kind": ..., "t": s, <fields>}`` (``from_dict``: an error names
  the missing, unknown or bad field) and, if it has one, the CLI shorthand ``kind@T[:arg]``
  (``from_shorthand``; ``presets`` name whole lists, e.g. ``pulses``);
* **apply**: ``phase = "state"``: ``apply(plant)`` changes the plant once, at the first sample
  t_k >= t (after the period's integration, so sample k already shows it); ``phase =
  "torque"``: ``torque_at(t)`` (2,) N m is added to the applied torque over every period that
  starts in [t, ``end_s``);
* **end time**: ``end_s = t + length_s`` (``length_field`` names the field that lasts: a reset's
  hold, a pulse's duration); recovery is measured from there;
* **sampling**: ``sample(t, spec, rng, robot)`` draws one from an organizer protocol's kind
  mapping (``dp_bringup/protocols/<name>.yaml``; ``protocol_keys`` lists its keys besides
  ``weight``); kinds without ``protocol_keys`` are not drawn by protocols.

Kinds (units: s, rad, rad/s, N m):
``{"kind": "jump", "t": s, "state": [q1, q2, dq1, dq2]}``: true state set instantly;
``{"kind": "reset", "t": s, "state": [4], "hold_s": s}``: organiser reset: positions forced to
the target and held at rest (zero velocity, controller torque ignored) for hold_s, then released
from ``state``;
``{"kind": "push", "t": s, "dq": [dq1, dq2]}``: velocity jump added;
``{"kind": "pulse", "t": s, "joint": 0|1, "duration_s": s, "torque_nm": N m}``: torque added on
a joint for the periods starting in [t, t + duration_s).
Registration order is report order (benchmark summaries list the sampled kinds in it).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

if TYPE_CHECKING:
    from .sim_plant import SimPlant

#: Two times closer than this (s) count as equal when matching events to period boundaries.
TIME_TOL_S = 1e-9

#: kind name -> class, in registration order.
REGISTRY: dict[str, type[Disturbance]] = {}


# ---------------------------------------------------------------- field converters


def _number(name: str, v: Any, nonneg: bool) -> float:
    if isinstance(v, bool):
        raise ValueError(f"'{name}' must be a number, got {v!r}")
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"'{name}' must be a number, got {v!r}") from None
    if not math.isfinite(x) or (nonneg and x < 0):
        raise ValueError(f"'{name}' must be a finite{' non-negative' if nonneg else ''} number, got {v!r}")
    return x


def _vector(name: str, v: Any, n: int) -> tuple[float, ...]:
    if isinstance(v, (str, bytes, Mapping)) or not isinstance(v, Iterable):
        raise ValueError(f"'{name}' must be a list of {n} numbers, got {v!r}")
    vals = tuple(_number(name, a, False) for a in v)
    if len(vals) != n:
        raise ValueError(f"'{name}' has {len(vals)} values, needs {n}")
    return vals


def _joint(name: str, v: Any) -> int:
    if isinstance(v, bool) or v not in (0, 1):
        raise ValueError(f"'{name}' must be 0 (shoulder) or 1 (elbow), got {v!r}")
    return int(v)


def number(unit: str, nonneg: bool = False) -> Any:
    """A float field [unit]; ``nonneg``: >= 0."""
    return field(metadata={"conv": lambda n, v: _number(n, v, nonneg), "unit": unit})


def vector(n: int, unit: str) -> Any:
    """A field of ``n`` floats [unit] (a tuple; a list in JSON)."""
    return field(metadata={"conv": lambda name, v: _vector(name, v, n), "unit": unit})


def joint() -> Any:
    """A joint index: 0 shoulder, 1 elbow."""
    return field(metadata={"conv": _joint, "unit": ""})


# ---------------------------------------------------------------- base class


@dataclass
class ShorthandContext:
    """What a CLI shorthand may depend on: the robot, and how many bare items of a kind came before."""

    robot: str
    seen: dict[str, int] = field(default_factory=dict)

    def count(self, key: str) -> int:
        """Number of earlier calls with ``key``, then counts this one."""
        n = self.seen.get(key, 0)
        self.seen[key] = n + 1
        return n


@dataclass(frozen=True)
class Disturbance:
    """One scheduled disturbance at ``t`` [s]; subclasses add their fields (see module doc)."""

    t: float = number("s")

    kind: ClassVar[str] = ""
    phase: ClassVar[str] = "state"                   # "state" (apply) or "torque" (torque_at)
    length_field: ClassVar[str | None] = None        # the field that lasts (s), if any
    shorthand: ClassVar[str | None] = None           # CLI form, e.g. "jump@T"
    presets: ClassVar[dict[str, tuple[str, ...]]] = {}
    protocol_keys: ClassVar[tuple[str, ...] | None] = None

    def __post_init__(self) -> None:
        for f in fields(self):                      # number() / vector() / joint() fields validate
            conv = f.metadata.get("conv")
            if conv is not None:
                object.__setattr__(self, f.name, conv(f.name, getattr(self, f.name)))

    # -------------------------------------------------------- parse

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Disturbance:
        """This kind from its JSON dict (``kind`` optional here); ValueError naming the field."""
        if d.get("kind", cls.kind) != cls.kind:
            raise ValueError(f"disturbance {dict(d)!r}: 'kind' is not {cls.kind!r}")
        names = cls.field_names()
        missing = [k for k in names if k not in d]
        extra = sorted(set(d) - set(names) - {"kind"})
        if missing or extra:
            what = ([f"missing fields {missing}"] if missing else []) + (
                [f"unknown fields {extra}"] if extra else [])
            raise ValueError(f"disturbance {dict(d)!r}: {', '.join(what)} "
                             f"({cls.kind} needs {list(names)})")
        try:
            return cls(**{k: d[k] for k in names})
        except ValueError as e:
            raise ValueError(f"disturbance {dict(d)!r}: {e}") from None

    @classmethod
    def from_shorthand(cls, t: float, arg: str, ctx: ShorthandContext) -> Disturbance:
        """From ``kind@T[:arg]`` (``arg`` "" if absent); kinds with ``shorthand`` override this."""
        raise ValueError(f"'{cls.kind}' has no @-shorthand; give it as a JSON object")

    def as_dict(self) -> dict[str, Any]:
        """The JSON form (vectors as lists)."""
        return {"kind": self.kind, **{k: list(v) if isinstance(v, tuple) else v
                                      for k, v in ((n, getattr(self, n)) for n in self.field_names())}}

    @property
    def values(self) -> dict[str, Any]:
        """The kind-specific fields (all but ``t``), as in the JSON form."""
        d = self.as_dict()
        del d["kind"], d["t"]
        return d

    # -------------------------------------------------------- apply

    def apply(self, plant: SimPlant) -> None:
        """phase "state": change ``plant`` (``x`` (4,) true state, ``t`` s, ``hold(...)``) once."""
        raise NotImplementedError

    def torque_at(self, t: float) -> np.ndarray:
        """phase "torque": torque (2,) N m added over the period starting at ``t`` [s]."""
        raise NotImplementedError

    # -------------------------------------------------------- end time

    @classmethod
    def length_of(cls, values: Mapping[str, Any]) -> float:
        """How long one lasts [s], from its JSON dict or event (``length_field``, 0 if absent)."""
        return float(values.get(cls.length_field, 0.0)) if cls.length_field else 0.0

    @property
    def length_s(self) -> float:
        return self.length_of(self.__dict__)

    @property
    def end_s(self) -> float:
        """Scheduled end [s]: ``t`` + ``length_s``."""
        return self.t + self.length_s

    # -------------------------------------------------------- report

    @classmethod
    def describe(cls, values: Mapping[str, Any]) -> str:
        """One line for the run report, from a report entry / event dict."""
        return cls.kind

    # -------------------------------------------------------- sampling

    @classmethod
    def sample(cls, t: float, spec: Mapping[str, Any], rng: np.random.Generator, robot: str
               ) -> Disturbance:
        """One drawn by an organizer protocol at ``t`` [s] (``spec``: the kind's protocol mapping)."""
        raise NotImplementedError(f"disturbance kind '{cls.kind}' is not drawn by protocols")


# ---------------------------------------------------------------- registry


def register(cls: type[Disturbance]) -> type[Disturbance]:
    """Class decorator: add a kind to ``REGISTRY`` (ValueError if the name is taken)."""
    if not cls.kind or cls.kind in REGISTRY or cls.phase not in ("state", "torque"):
        raise ValueError(f"disturbance class {cls.__name__}: kind {cls.kind!r} empty or taken, "
                         f"or phase {cls.phase!r} not 'state' / 'torque'")
    REGISTRY[cls.kind] = cls
    return cls


def unregister(kind: str) -> None:
    """Remove a kind (tests registering their own)."""
    REGISTRY.pop(kind, None)


def kind_class(kind: Any, where: str = "disturbance") -> type[Disturbance]:
    """The class of ``kind``; ValueError listing the known kinds."""
    if not isinstance(kind, str) or kind not in REGISTRY:
        raise ValueError(f"{where}: 'kind' {kind!r} is not one of {sorted(REGISTRY)}")
    return REGISTRY[kind]


def from_dict(d: Any) -> Disturbance:
    """A JSON dict -> its ``Disturbance``; ValueError naming the bad field."""
    if not isinstance(d, Mapping):
        raise ValueError(f"disturbance {d!r}: expected a JSON object with 'kind' and 't'")
    return kind_class(d.get("kind"), f"disturbance {dict(d)!r}").from_dict(d)


def parse_json(text: str) -> list[Disturbance]:
    """JSON list of disturbance dicts -> validated ``Disturbance`` list, sorted by time (stable)."""
    try:
        raw = json.loads(text or "[]")
    except json.JSONDecodeError as e:
        raise ValueError(f"disturbances is not valid JSON: {e}") from None
    if not isinstance(raw, list):
        raise ValueError("disturbances must be a JSON list of dicts")
    return sorted((from_dict(d) for d in raw), key=lambda d: d.t)


def to_json(items: Iterable[Disturbance | Mapping[str, Any]]) -> str:
    """The plant's ``disturbances`` parameter from disturbances or dicts (validated)."""
    dicts = [d.as_dict() if isinstance(d, Disturbance) else dict(d) for d in items]
    text = json.dumps(dicts)
    parse_json(text)
    return text


def is_disturbance_event(e: Mapping[str, Any]) -> bool:
    """A plant event of a registered kind applied (not its release or another event)."""
    return e.get("kind") == "disturbance" and e.get("type") in REGISTRY


def event_end_s(e: Mapping[str, Any]) -> float:
    """When a plant event's disturbance ends [s]: applied time + its length."""
    return float(e.get("t_applied", e["t"])) + REGISTRY[e["type"]].length_of(e)


def sampled_kinds() -> list[str]:
    """Kinds organizer protocols can draw, in registration order."""
    return [k for k, c in REGISTRY.items() if c.protocol_keys is not None]


def check_protocol_kinds(kinds: Mapping[str, Any], where: str) -> None:
    """ValueError naming the kind or key a protocol's ``kinds`` mapping gets wrong."""
    unknown = sorted(set(kinds) - set(sampled_kinds()))
    if unknown:
        raise ValueError(f"{where}: unknown disturbance kind(s) {unknown} (protocols draw {sampled_kinds()})")
    for name, spec in kinds.items():
        if not isinstance(spec, Mapping):
            raise ValueError(f"{where}: kinds.{name} must be a mapping")
        allowed = ("weight", *(REGISTRY[name].protocol_keys or ()))
        bad = sorted(set(spec) - set(allowed))
        if bad:
            raise ValueError(f"{where}: kinds.{name}: unknown key(s) {bad} (allowed: {list(allowed)})")


def sample_protocol(kinds: Mapping[str, Mapping[str, Any]], times: Sequence[float], robot: str,
                    rng: np.random.Generator) -> list[Disturbance]:
    """One disturbance per time: kind drawn with the protocol's weights, then its own draws."""
    names = sorted(kinds)
    w = np.array([float(kinds[k].get("weight", 1.0)) for k in names])
    out: list[Disturbance] = []
    for t in times:
        kind = names[int(rng.choice(len(names), p=w / w.sum()))]
        out.append(REGISTRY[kind].sample(float(t), kinds[kind], rng, robot))
    return out


def shorthand_forms() -> list[str]:
    """The CLI forms: each kind's ``kind@...`` and the preset names."""
    return ([c.shorthand for c in REGISTRY.values() if c.shorthand]
            + [p for c in REGISTRY.values() for p in c.presets])


def parse_shorthand(items: Sequence[str], robot: str) -> list[dict[str, Any]]:
    """CLI strings (``kind@T[:arg]``, preset names, JSON objects) -> the plant's dicts, by time."""
    presets = {name: list(v) for c in REGISTRY.values() for name, v in c.presets.items()}
    expanded: list[str] = []
    for it in items:
        it = it.strip()
        expanded.extend(presets.get(it, [it]))
    ctx = ShorthandContext(robot)
    forms = ", ".join(shorthand_forms())
    out: list[dict[str, Any]] = []
    for it in expanded:
        if it.startswith("{"):
            d = json.loads(it)
            from_dict(d)                  # a clear error now rather than in the plant
            out.append(d)
            continue
        kind, _, rest = it.partition("@")
        if not rest:
            raise ValueError(f"disturbance '{it}': expected {forms} or JSON")
        t_text, _, arg = rest.partition(":")
        try:
            t = float(t_text)
        except ValueError:
            raise ValueError(f"disturbance '{it}': time '{t_text}' is not a number (s)") from None
        cls = REGISTRY.get(kind)
        if cls is None or not cls.shorthand:
            known = [k for k, c in REGISTRY.items() if c.shorthand]
            raise ValueError(f"disturbance '{it}': unknown kind '{kind}' ({', '.join(known)})")
        try:
            out.append(cls.from_shorthand(t, arg, ctx).as_dict())
        except ValueError as e:
            raise ValueError(f"disturbance '{it}': {e}") from None
    return sorted(out, key=lambda d: float(d["t"]))


# ---------------------------------------------------------------- the kinds


def _signed(rng: np.random.Generator) -> float:
    return float(rng.choice([-1.0, 1.0]))


@register
@dataclass(frozen=True)
class Jump(Disturbance):
    """True state set instantly (the spec's disturbance test: positions only, at rest)."""

    state: tuple[float, ...] = vector(4, "rad, rad/s")

    kind: ClassVar[str] = "jump"
    shorthand: ClassVar[str | None] = "jump@T"
    presets: ClassVar[dict[str, tuple[str, ...]]] = {"jump": ("jump@5",)}
    #: ``jump@T``: to [pi - 0.25, 0.25] rad at rest.
    PRESET_STATE: ClassVar[tuple[float, ...]] = (math.pi - 0.25, 0.25, 0.0, 0.0)

    @classmethod
    def from_shorthand(cls, t: float, arg: str, ctx: ShorthandContext) -> Jump:
        if arg:
            raise ValueError("jump@T takes no ':' argument")
        return cls(t=t, state=cls.PRESET_STATE)

    def apply(self, plant: SimPlant) -> None:
        plant.x = np.array(self.state, dtype=float)

    @classmethod
    def describe(cls, values: Mapping[str, Any]) -> str:
        return f"jump to {np.round(values.get('state', []), 3).tolist()}"


@register
@dataclass(frozen=True)
class Reset(Disturbance):
    """Organiser reset: held at rest at the target's positions for ``hold_s``, released at ``state``."""

    state: tuple[float, ...] = vector(4, "rad, rad/s")
    hold_s: float = number("s", nonneg=True)

    kind: ClassVar[str] = "reset"
    length_field: ClassVar[str | None] = "hold_s"
    protocol_keys: ClassVar[tuple[str, ...] | None] = ("hold_s", "position_range", "velocity_range")

    def apply(self, plant: SimPlant) -> None:
        target = np.array(self.state, dtype=float)
        if self.hold_s > TIME_TOL_S:
            plant.x = np.concatenate([target[:2], np.zeros(2)])
            plant.hold(plant.t + self.hold_s, target, self.kind)
        else:
            plant.x = target

    @classmethod
    def sample(cls, t: float, spec: Mapping[str, Any], rng: np.random.Generator, robot: str) -> Reset:
        lo, hi = spec.get("position_range", [-math.pi, math.pi])
        vlo, vhi = spec.get("velocity_range", [0.0, 0.0])
        state = [*rng.uniform(lo, hi, 2), *rng.uniform(vlo, vhi, 2)]
        return cls(t=t, state=tuple(float(v) for v in state), hold_s=float(spec.get("hold_s", 1.0)))


@register
@dataclass(frozen=True)
class Push(Disturbance):
    """Velocity jump ``dq`` (2,) rad/s added to the true state."""

    dq: tuple[float, ...] = vector(2, "rad/s")

    kind: ClassVar[str] = "push"
    protocol_keys: ClassVar[tuple[str, ...] | None] = ("joints", "magnitude_range_rad_s")

    def apply(self, plant: SimPlant) -> None:
        plant.x[2:4] += self.dq

    @classmethod
    def sample(cls, t: float, spec: Mapping[str, Any], rng: np.random.Generator, robot: str) -> Push:
        j = int(rng.choice(spec.get("joints", [0, 1])))
        lo, hi = spec.get("magnitude_range_rad_s", [0.0, 3.0])
        dq = [0.0, 0.0]
        dq[j] = float(rng.uniform(lo, hi) * _signed(rng))
        return cls(t=t, dq=tuple(dq))


@register
@dataclass(frozen=True)
class Pulse(Disturbance):
    """Torque ``torque_nm`` on ``joint`` over the periods starting in [t, t + duration_s)."""

    joint: int = joint()
    duration_s: float = number("s", nonneg=True)
    torque_nm: float = number("N m")

    kind: ClassVar[str] = "pulse"
    phase: ClassVar[str] = "torque"
    length_field: ClassVar[str | None] = "duration_s"
    shorthand: ClassVar[str | None] = "pulse@T[:mNm]"
    presets: ClassVar[dict[str, tuple[str, ...]]] = {"pulses": ("pulse@7", "pulse@9")}
    protocol_keys: ClassVar[tuple[str, ...] | None] = ("joint", "torque_nm", "duration_s")
    #: ``pulse@T``: the spec's 0.1-s, 15 mN m pulse on the passive joint.
    PRESET_TORQUE_NM: ClassVar[float] = 0.015
    PRESET_DURATION_S: ClassVar[float] = 0.1

    @classmethod
    def from_shorthand(cls, t: float, arg: str, ctx: ShorthandContext) -> Pulse:
        """``pulse@T:MNM`` signed mN m; bare ``pulse@T`` alternate +, -, +, ... in the order given."""
        from dp_model.robots import get_robot

        if arg:
            torque = _number("mNm", arg, False) * 1e-3
        else:
            torque = (1.0 if ctx.count("pulse") % 2 == 0 else -1.0) * cls.PRESET_TORQUE_NM
        return cls(t=t, joint=get_robot(ctx.robot).passive, duration_s=cls.PRESET_DURATION_S,
                   torque_nm=torque)

    def torque_at(self, t: float) -> np.ndarray:
        tau = np.zeros(2)
        tau[self.joint] = self.torque_nm
        return tau

    @classmethod
    def describe(cls, values: Mapping[str, Any]) -> str:
        return (f"pulse {values.get('torque_nm', 0) * 1e3:+.0f} mN m on joint {values.get('joint')} "
                f"for {values.get('duration_s')} s")

    @classmethod
    def sample(cls, t: float, spec: Mapping[str, Any], rng: np.random.Generator, robot: str) -> Pulse:
        from dp_model.robots import get_robot

        j = spec.get("joint", "passive")
        r = get_robot(robot)
        jt = r.passive if j == "passive" else (r.active if j == "active" else int(j))
        return cls(t=t, joint=jt, duration_s=float(spec.get("duration_s", 0.1)),
                   torque_nm=float(spec["torque_nm"]) * _signed(rng))


__all__ = [
    "REGISTRY", "TIME_TOL_S", "Disturbance", "Jump", "Pulse", "Push", "Reset", "ShorthandContext",
    "check_protocol_kinds", "event_end_s", "from_dict", "is_disturbance_event", "joint", "kind_class",
    "number", "parse_json", "parse_shorthand", "register", "sample_protocol", "sampled_kinds",
    "shorthand_forms", "to_json", "unregister", "vector",
]
