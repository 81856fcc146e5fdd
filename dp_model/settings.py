"""One definition per setting: default, description, unit, validation, read-only (no rclpy).

A config dataclass declares each field with ``setting(...)`` (ros2_control's
generate_parameter_library YAML is the model: type from the annotation, default, description,
validation, read-only). Everything else derives from that one definition:

- ``check_settings(cfg)`` (called from the dataclass's ``__post_init__``) enforces ranges,
  choices and array lengths with an error naming the class and field;
- ``dp_msgs_py.runtime.declare_dataclass`` declares one ROS parameter per field with a
  ``ParameterDescriptor`` (description, read_only, ranges, fixed type), and
  ``dp_msgs_py.runtime.watch_dataclass`` applies or refuses a ``set_parameters`` call;
- ``from_mapping(cls, values, where)`` reads a YAML mapping of *overrides* (unknown keys and
  wrong types are errors naming ``where`` and the field): shipped YAML files hold only values
  that differ from the defaults, so each setting has exactly one default;
- ``params_yaml_text(node, classes)`` writes a full, commented params file from the schema.

``read_only`` (default True) means "fixed once the node runs": set it False only where the
owner applies a new value live (its ``set_config``), so ``ros2 param set`` never appears to
work and change nothing.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

#: Key of a field's ``Setting`` in ``dataclasses.field(metadata=...)``.
SETTING_KEY = "dp_setting"


@dataclass(frozen=True)
class Setting:
    """What the schema says about one field (its type and default live on the field)."""

    description: str
    unit: str = ""
    min: float | None = None          # inclusive lower bound (numbers, or each array entry)
    max: float | None = None          # inclusive upper bound
    min_exclusive: bool = False       # the lower bound itself is not allowed (e.g. a period)
    choices: tuple[Any, ...] = ()     # allowed values (strings, ints)
    length: int | tuple[int, ...] | None = None   # allowed array length(s)
    read_only: bool = True            # False: the node applies a change live

    def text(self) -> str:
        """Description with unit and validation, as shown in a descriptor or a YAML comment."""
        parts = [self.description + (f" [{self.unit}]" if self.unit else "")]
        if self.choices:
            parts.append("one of " + ", ".join(str(c) for c in self.choices))
        if self.min is not None or self.max is not None:
            lo = "-inf" if self.min is None else f"{self.min:g}"
            hi = "inf" if self.max is None else f"{self.max:g}"
            parts.append(f"range {'(' if self.min_exclusive else '['}{lo}, {hi}]")
        if self.length is not None:
            lengths = (self.length,) if isinstance(self.length, int) else self.length
            parts.append("length " + " or ".join(map(str, lengths)))
        if not self.read_only:
            parts.append("changeable at run time")
        return "; ".join(parts)


def setting(default: Any, description: str, *, unit: str = "", min: float | None = None,
            max: float | None = None, min_exclusive: bool = False, choices: Iterable[Any] = (),
            length: int | tuple[int, ...] | None = None, read_only: bool = True) -> Any:
    """A dataclass field with its ``Setting``; list defaults are copied per instance."""
    meta = {SETTING_KEY: Setting(description, unit, min, max, min_exclusive, tuple(choices),
                                 length, read_only)}
    if isinstance(default, list):
        return dataclasses.field(default_factory=lambda: list(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def setting_of(f: dataclasses.Field) -> Setting:
    """The field's ``Setting`` (a plain field: no description, read-only)."""
    return f.metadata.get(SETTING_KEY) or Setting("")


def field_default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    raise TypeError(f"{f.name} has no default")


def defaults(cls: type) -> dict[str, Any]:
    """Every field's default."""
    return {f.name: field_default(f) for f in dataclasses.fields(cls)}


def schema(cls: type) -> dict[str, tuple[dataclasses.Field, Setting]]:
    """name -> (field, setting), in declaration order."""
    return {f.name: (f, setting_of(f)) for f in dataclasses.fields(cls)}


def type_hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _is_seq(tp: Any) -> bool:
    return typing.get_origin(tp) in (list, tuple)


def _elem(tp: Any) -> Any:
    args = [a for a in typing.get_args(tp) if a is not Ellipsis]
    return args[0] if args else Any


def coerce(cls: type, name: str, value: Any) -> Any:
    """``value`` as field ``name``'s annotated type (int -> float, list <-> tuple); TypeError
    naming the field if it cannot be (a bool is never a number, a string never a list)."""
    tp = type_hints(cls)[name]

    def scalar(t: Any, v: Any) -> Any:
        if t is float:
            if isinstance(v, bool) or not isinstance(v, (int, float, str)):
                raise TypeError
            return float(v)       # YAML 1.1 reads "1e5" as a string
        if t is int:
            if isinstance(v, bool) or not (isinstance(v, int) or (isinstance(v, float) and v.is_integer())):
                raise TypeError
            return int(v)
        if t is bool:
            if not isinstance(v, bool):
                raise TypeError
            return v
        if t is str:
            if not isinstance(v, str):
                raise TypeError
            return v
        return v

    try:
        if _is_seq(tp):
            if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
                raise TypeError
            items = [scalar(_elem(tp), v) for v in value]
            return tuple(items) if typing.get_origin(tp) is tuple else items
        return scalar(tp, value)
    except (TypeError, ValueError):
        tname = getattr(tp, "__name__", str(tp))
        raise TypeError(f"{cls.__name__}.{name}: expected {tname}, got {value!r}") from None


def check_settings(cfg: Any) -> None:
    """ValueError naming ``Class.field`` for a value outside its range, choices or length."""
    cls = type(cfg)
    for name, (_, s) in schema(cls).items():
        v = getattr(cfg, name)
        where = f"{cls.__name__}.{name}"
        if s.choices and v not in s.choices:
            raise ValueError(f"{where} = {v!r}: expected one of {list(s.choices)}")
        values = list(v) if isinstance(v, (list, tuple)) else [v]
        if s.length is not None and isinstance(v, (list, tuple)):
            allowed = (s.length,) if isinstance(s.length, int) else s.length
            if len(v) not in allowed:
                raise ValueError(f"{where}: expected {' or '.join(map(str, allowed))} values, got {len(v)}")
        for x in values:
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                continue
            if s.min is not None and (x < s.min or (s.min_exclusive and x == s.min) or math.isnan(x)):
                rel = ">" if s.min_exclusive else ">="
                raise ValueError(f"{where} = {v!r}: must be {rel} {s.min:g}{' ' + s.unit if s.unit else ''}")
            if s.max is not None and (x > s.max or math.isnan(x)):
                raise ValueError(f"{where} = {v!r}: must be <= {s.max:g}{' ' + s.unit if s.unit else ''}")


def unknown_keys(classes: Iterable[type], values: Mapping[str, Any]) -> list[str]:
    """Keys of ``values`` that no class of ``classes`` has as a field."""
    names = {f.name for c in classes for f in dataclasses.fields(c)}
    return sorted(set(values) - names)


def pick(cls: type, values: Mapping[str, Any]) -> dict[str, Any]:
    """The entries of ``values`` that are fields of ``cls``."""
    names = {f.name for f in dataclasses.fields(cls)}
    return {k: v for k, v in values.items() if k in names}


def from_mapping(cls: type, values: Mapping[str, Any], where: str = "", **overrides: Any) -> Any:
    """``cls(**values, **overrides)`` after checking keys and types; errors name ``where``."""
    prefix = f"{where}: " if where else ""
    bad = unknown_keys([cls], values)
    if bad:
        raise ValueError(f"{prefix}unknown {cls.__name__} field(s) {bad}")
    merged = {**values, **overrides}
    try:
        return cls(**{k: coerce(cls, k, v) for k, v in merged.items()})
    except (TypeError, ValueError) as e:
        raise ValueError(f"{prefix}{e}") from e


def yaml_scalar(v: Any) -> str:
    """``v`` as YAML 1.1 that reads back as the same type (a float always has a dot)."""
    import json

    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(yaml_scalar(x) for x in v) + "]"
    if isinstance(v, float):
        r = repr(v)
        mant, e, exp = r.partition("e")
        if "." not in mant and mant not in ("inf", "-inf", "nan"):
            mant += ".0"
        return mant + (e + (exp if exp[:1] in "+-" else "+" + exp) if e else "")
    return json.dumps(v)


def params_yaml_text(node: str, classes: Iterable[type], header: str = "") -> str:
    """A full ROS params file for ``node`` from the schema: every field's default and text."""
    lines = [f"# Parameters of node '{node}' and their defaults, generated from the schema",
             "# (dp_model.settings; regenerate: python -m dp_bringup.params_files).",
             *[f"# {h}" for h in header.splitlines() if h],
             f"{node}:", "  ros__parameters:"]
    for cls in classes:
        lines.append(f"    # ---- {cls.__module__}.{cls.__name__}")
        for name, (f, s) in schema(cls).items():
            lines.append(f"    {name}: {yaml_scalar(field_default(f))}    # {s.text()}")
    return "\n".join(lines) + "\n"


__all__ = ["SETTING_KEY", "Setting", "setting", "setting_of", "defaults", "schema", "coerce",
           "check_settings", "unknown_keys", "pick", "from_mapping", "params_yaml_text", "yaml_scalar",
           "field_default"]
