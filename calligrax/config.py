"""One config tree, one override syntax: frozen dataclasses <-> JSON dicts and `FIELD=VALUE`.

Every command's config is a tree of frozen typed dataclasses (`TrainConfig`, `EvalConfig`,
`PlannerRules` inside either). This module reads and overrides any such tree, knowing none:

- `to_dict` / `from_dict`: the tree as nested JSON-able dicts (tuples as lists) and back; a
  missing field keeps its default.
- `parse_override`: `"model.latent_dim=32"` -> `{"model": {"latent_dim": "32"}}`.
- `merge` / `apply_overrides`: overrides (dicts, or `FIELD.SUB=VALUE` strings) applied in
  order, every name checked against the tree.
- A value, a JSON one or a command line's string, is coerced to its field's type: bools
  (`true|false|1|0|yes|no|on|off`), ints (jax's int32 range), finite floats, strings,
  tuples (`8,16,32` or `[8, 16, 32]`), `X | None` (`none`, `off`, `null`: None) and nested
  sections. A section is set field by field (`rules.press=false`), or whole by the name of a
  preset where its class has `presets()` (`rules=none`); JSON null sets an optional section
  to None.
- `removed`: fields that no longer exist, by dotted path -> (off value, decision anchor): a
  saved config holding one at its off value loads without it; any other value is refused in
  one line naming the decision.

Errors are one-line `ConfigError`s that name the field and say what is valid. Why one parser
for every command: docs/decisions.md#one-parser.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Iterable, Mapping
from typing import Any

from calligrax.errors import ConfigError

Removed = Mapping[str, tuple[Any, str]]
"""Removed fields: dotted path -> (the value that still loads, its docs/decisions.md anchor)."""

NONE_REMOVED: Removed = types.MappingProxyType({})
"""No removed fields: the default of a tree that never removed one."""

INT_MIN, INT_MAX = -(2**31), 2**31 - 1
"""The range of every int field: jax's int32 (steps, seeds and sizes all become one)."""

_TRUE, _FALSE = ("true", "1", "yes", "on"), ("false", "0", "no", "off")
_NONE = ("none", "off", "null")


def to_dict(cfg: Any) -> dict:
    """A config dataclass -> nested JSON-able dict (tuples as lists)."""
    out = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            value = to_dict(value)
        elif isinstance(value, tuple):
            value = list(value)
        out[f.name] = value
    return out


def fields(cls: type) -> dict[str, Any]:
    """Field name -> resolved type of a config dataclass."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _join(where: str, name: str) -> str:
    return f"{where}.{name}" if where else name


def _optional(hint: Any) -> Any:
    """X of a hint `X | None`, else None."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(hint)) == 2:
            return args[0]
    return None


def _section(hint: Any) -> type | None:
    """The dataclass of a hint `X` or `X | None`, else None."""
    inner = _optional(hint) or hint
    return inner if isinstance(inner, type) and dataclasses.is_dataclass(inner) else None


def _unknown(where: str, name: str, cls: type) -> ConfigError:
    return ConfigError(
        f"unknown config field {_join(where, name)!r}; valid fields{' of ' + where if where else ''}: "
        + ", ".join(fields(cls))
    )


def _presets(cls: type) -> dict[str, Any]:
    return cls.presets() if hasattr(cls, "presets") else {}


def _preset(cls: type, value: Any, where: str) -> Any:
    """The preset of section `cls` that `value` names (ConfigError saying what is valid)."""
    presets = _presets(cls)
    if isinstance(value, str) and value.strip().lower() in presets:
        return presets[value.strip().lower()]
    names = list(fields(cls))
    valid = f"one of its presets ({', '.join(presets)}), or " if presets else ""
    raise ConfigError(
        f"{where}={value!r}: {where} is a section; give {valid}its fields, e.g. "
        f"{where}.{names[0]}=...; fields: {', '.join(names)}"
    )


def _type_name(hint: Any) -> str:
    if (inner := _optional(hint)) is not None:
        return f"{_type_name(inner)} or none (off)"
    if typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        example = {int: "8,16,32", float: "0.4,0,1", str: "a,b,c"}.get(args[0], "a,b,c")
        plural = f"{_type_name(args[0]).split(' ', 1)[-1]}s"
        if args[1:] == (Ellipsis,):
            return f"a list of {plural}, e.g. {example}"
        return f"{len(args)} {plural}, e.g. {','.join(example.split(',')[: len(args)])}"
    return {bool: "true or false", int: "an int", float: "a number", str: "a string"}.get(
        hint, str(hint)
    )


def _coerce_tuple(value: Any, hint: Any, where: str, bad: ConfigError) -> tuple:
    if isinstance(value, str):
        text = value.strip().strip("[]()")
        value = [v for v in text.replace(" ", "").split(",") if v]
    if not isinstance(value, list | tuple):
        raise bad
    args = typing.get_args(hint)
    if args[1:] == (Ellipsis,):
        args = (args[0],) * len(value)
    elif len(value) != len(args):
        raise bad
    return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))


def _coerce_number(value: Any, hint: type, where: str, bad: ConfigError) -> int | float:
    if isinstance(value, str):
        try:
            value = hint(value)
        except ValueError:
            raise bad from None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise bad
    if hint is float:
        if not math.isfinite(value):
            raise bad
        return float(value)
    if not isinstance(value, int):
        raise bad
    if not INT_MIN <= value <= INT_MAX:
        raise ConfigError(
            f"{where}={value}: out of range; an int field takes [{INT_MIN}, {INT_MAX}]"
        )
    return value


def _coerce(value: Any, hint: Any, where: str, removed: Removed = NONE_REMOVED) -> Any:  # noqa: PLR0911
    """A JSON value or a CLI string -> the field's type (ConfigError naming the field)."""
    if (section := _section(hint)) is not None:
        if value is None and section is not hint:
            return None
        if isinstance(value, str):
            return _preset(section, value, where)
        return from_dict(value, section, where, removed)
    bad = ConfigError(f"{where}={value!r}: expected {_type_name(hint)}")
    if (inner := _optional(hint)) is not None:
        if value is None or (isinstance(value, str) and value.strip().lower() in _NONE):
            return None
        try:
            return _coerce(value, inner, where)
        except ConfigError:
            raise bad from None
    if typing.get_origin(hint) is tuple:
        return _coerce_tuple(value, hint, where, bad)
    if hint is bool:
        if isinstance(value, bool):
            return value
        text = value.strip().lower() if isinstance(value, str) else None
        if text not in (*_TRUE, *_FALSE):
            raise bad
        return text in _TRUE
    if hint in (int, float):
        return _coerce_number(value, hint, where, bad)
    if hint is str:
        if not isinstance(value, str):
            raise bad
        return value
    raise ConfigError(f"{where}: unsupported config type {hint}")


def _check_removed(name: str, value: Any, removed: Removed) -> None:
    """Passes a removed field at its off value (a CLI string too); refuses any other."""
    off, anchor = removed[name]
    try:
        same = _coerce(value, type(off), name) == off
    except ConfigError:
        same = False
    if not same:
        raise ConfigError(
            f"config field {name}={value!r} was removed (docs/decisions.md#{anchor}); "
            f"only its off value {off!r} still loads"
        )


def from_dict(d: Any, cls: type, where: str = "", removed: Removed = NONE_REMOVED) -> Any:
    """Nested dict -> config dataclass `cls`; missing fields keep their defaults.

    Raises:
      ConfigError: an unknown field (listing the valid ones) or a value of the wrong type.
    """
    if not isinstance(d, dict):
        raise ConfigError(f"{where or 'config'}: expected a JSON object of fields, got {d!r}")
    hints = fields(cls)
    kwargs = {}
    for name, value in d.items():
        full = _join(where, name)
        if full in removed:
            _check_removed(full, value, removed)
            continue
        if name not in hints:
            raise _unknown(where, name, cls)
        kwargs[name] = _coerce(value, hints[name], full, removed)
    return cls(**kwargs)


def merge(
    base: dict, overrides: dict, cls: type, where: str = "", removed: Removed = NONE_REMOVED
) -> dict:
    """Deep-merges an override dict into a config dict of `cls`, checking every name; a section
    given a string becomes that preset, and later fields apply on top."""
    out = dict(base)
    hints = fields(cls)
    for name, value in overrides.items():
        full = _join(where, name)
        if full in removed:  # a run's config.json from before the removal
            _check_removed(full, value, removed)
            continue
        if name not in hints:
            raise _unknown(where, name, cls)
        section = _section(hints[name])
        if section is None and isinstance(value, dict):
            raise ConfigError(f"{full} is not a section: set it whole, {full}=VALUE")
        if section is None:
            out[name] = value
        elif isinstance(value, dict):
            out[name] = merge(base.get(name) or {}, value, section, full, removed)
        elif value is None and section is not hints[name]:
            out[name] = None
        else:
            out[name] = to_dict(_preset(section, value, full))
    return out


def parse_override(text: str) -> dict:
    """`"model.latent_dim=32"` -> `{"model": {"latent_dim": "32"}}` (value still a string)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected FIELD=VALUE, e.g. rules.press=false")
    path, value = text.split("=", 1)
    names = path.strip().split(".")
    if not all(names):
        raise ConfigError(f"override {text!r}: bad field name {path!r}")
    nested: dict = {names[-1]: value}
    for name in reversed(names[:-1]):
        nested = {name: nested}
    return nested


def apply_overrides(cfg: Any, *overrides: dict | str, removed: Removed = NONE_REMOVED) -> Any:
    """`cfg` (any config dataclass) with nested-dict or `FIELD=VALUE` overrides applied in order."""
    cls = type(cfg)
    d = to_dict(cfg)
    for o in overrides:
        d = merge(d, parse_override(o) if isinstance(o, str) else o, cls, removed=removed)
    return from_dict(d, cls, removed=removed)


def overridden(overrides: Iterable[dict | str]) -> set[str]:
    """The top-level fields that the overrides set."""
    return {name for o in overrides for name in (parse_override(o) if isinstance(o, str) else o)}
