"""Typed, validated configuration objects built from plain YAML mappings.

Every config of the host is a tree of frozen dataclasses. Fields carry their documentation and
range in ``metadata`` so the loader, the error messages and the README's configuration reference
all come from one description. Validation happens once, at the edge: after :func:`build`, code
holds typed objects and never looks at YAML again.

An error always names the file, the dotted key and the offending value, e.g.::

    configs/stage.yaml: limits.soft_stroke_mm: expected a finite number, got nan
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import types
import typing
from dataclasses import MISSING, dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

from pumhil.config.inputs import InputError, load_yaml, load_yaml_file


class FieldError(ValueError):
    """Raised by a config dataclass' ``validate()``: ``key`` is relative to that dataclass."""

    def __init__(self, key: str, message: str):
        self.key = key
        self.message = message
        super().__init__(f"{key}: {message}")


class ConfigError(ValueError):
    """A bad input: names the file, the key and the value. Exit code 2, nothing moves."""

    def __init__(self, source: str, key: str, message: str):
        self.source = source
        self.key = key
        self.detail = message
        where = f"{source}: {key}: " if key else f"{source}: "
        super().__init__(where + message)


def spec(default: Any = MISSING, *, doc: str, min: float | None = None, max: float | None = None,
         exclusive_min: bool = False, default_factory: Any = MISSING) -> Any:
    """A dataclass field with documentation and an optional numeric range."""
    md = {"doc": doc, "min": min, "max": max, "exclusive_min": exclusive_min}
    if default_factory is not MISSING:
        return field(default_factory=default_factory, metadata=md)
    return field(default=default, metadata=md)


def _did_you_mean(name: str, choices: typing.Iterable[str]) -> str:
    close = difflib.get_close_matches(name, list(choices), n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _check_number(value: Any, source: str, path: str, f: dataclasses.Field | None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(source, path, f"expected a finite number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ConfigError(source, path, f"expected a finite number, got {value!r}")
    if f is not None:
        lo, hi = f.metadata.get("min"), f.metadata.get("max")
        if lo is not None:
            if f.metadata.get("exclusive_min") and not v > lo:
                raise ConfigError(source, path, f"must be > {lo:g}, got {value!r}")
            if v < lo:
                raise ConfigError(source, path, f"must be >= {lo:g}, got {value!r}")
        if hi is not None and v > hi:
            raise ConfigError(source, path, f"must be <= {hi:g}, got {value!r}")
    return v


def _convert(tp: Any, value: Any, source: str, path: str, f: dataclasses.Field | None) -> Any:
    origin = get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        members = [a for a in get_args(tp) if a is not type(None)]
        if value is None:
            if type(None) in get_args(tp):
                return None
            raise ConfigError(source, path, "a value is required, got null")
        return _convert(members[0], value, source, path, f)
    if value is None:
        raise ConfigError(source, path, "a value is required, got null")
    if origin is Literal:
        choices = get_args(tp)
        if value not in choices:
            hint = _did_you_mean(str(value), [str(c) for c in choices])
            raise ConfigError(source, path, f"expected one of {', '.join(map(str, choices))}, got {value!r}{hint}")
        return value
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return build(tp, value, source, path)
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(source, path, f"expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, source, f"{path}[{i}]", f) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(source, path, f"expected a list of {len(args)} values, got {value!r}")
        return tuple(_convert(a, v, source, f"{path}[{i}]", f) for i, (a, v) in enumerate(zip(args, value)))
    if origin is dict:
        kt, vt = get_args(tp)
        if not isinstance(value, dict):
            raise ConfigError(source, path, f"expected a mapping, got {value!r}")
        return {str(k): _convert(vt, v, source, _join(path, str(k)), f) for k, v in value.items()}
    if tp is float:
        return _check_number(value, source, path, f)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(source, path, f"expected an integer, got {value!r}")
        _check_number(value, source, path, f)
        return int(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(source, path, f"expected true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(source, path, f"expected a string, got {value!r}")
        return value
    if tp is Any:
        return value
    raise TypeError(f"unsupported config type {tp!r} at {path}")


def build(cls: type, data: Any, source: str, path: str = "") -> Any:
    """Validate a mapping into the dataclass ``cls``; raise :class:`ConfigError` on any flaw."""
    if not isinstance(data, dict):
        raise ConfigError(source, path or "(top level)", f"expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for key in data:
        if key not in fields:
            raise ConfigError(source, _join(path, str(key)),
                              f"unknown key{_did_you_mean(str(key), fields)}")
    kwargs = {}
    for name, f in fields.items():
        key = _join(path, name)
        if name in data:
            kwargs[name] = _convert(hints[name], data[name], source, key, f)
        elif f.default is MISSING and f.default_factory is MISSING:
            raise ConfigError(source, key, "missing (required)")
    try:
        obj = cls(**kwargs)
    except ConfigError:
        raise
    except ValueError as exc:
        raise ConfigError(source, path or "(top level)", str(exc)) from None
    check = getattr(obj, "validate", None)
    if check is not None:
        try:
            check()
        except ConfigError:
            raise
        except FieldError as exc:
            raise ConfigError(source, _join(path, exc.key), exc.message) from None
        except ValueError as exc:
            raise ConfigError(source, path or "(top level)", str(exc)) from None
    return obj


def read_yaml(path: str | Path) -> dict:
    """Read a YAML mapping strictly (pumhil/config/inputs.py); any flaw is a :class:`ConfigError`."""
    p = Path(path)
    try:
        data = load_yaml_file(p)
    except InputError as exc:
        raise ConfigError(_at(str(p), exc.line), "", exc.message) from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(str(p), "", f"expected a mapping at the top level, got {type(data).__name__}")
    return data


def _at(source: str, line: int) -> str:
    return f"{source}:{line}" if line else source


def _set_source(item: str) -> str:
    """``--set key=value`` as a message names it (a long value shortened)."""
    return f"--set {item}" if len(item) <= 80 else f"--set {item[:77]}..."


def _set_value(item: str, raw: str) -> Any:
    """A ``--set`` value, read by the same loader as the files (YAML 1.2 numbers, bounds)."""
    try:
        return load_yaml(raw)
    except InputError as exc:
        raise ConfigError(_set_source(item), "", exc.message) from None


def apply_overrides(cls: type, data: dict, overrides: typing.Iterable[str], source: str) -> dict:
    """Apply ``key.sub=value`` overrides (values parsed as YAML) to a raw mapping.

    The key must exist in the schema of ``cls``, so a typo is caught with a did-you-mean
    before anything runs; the value is validated with the rest by :func:`build`.
    """
    out = _deepcopy(data)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(_set_source(item), "", "expected key=value")
        key, raw = item.split("=", 1)
        key = key.strip()
        value = _set_value(item, raw)
        parts = key.split(".")
        tp: Any = cls
        node = out
        for i, part in enumerate(parts):
            tp = _strip_optional(tp)
            if dataclasses.is_dataclass(tp):
                names = {f.name: f for f in dataclasses.fields(tp)}
                if part not in names:
                    raise ConfigError(_set_source(item), key,
                                      f"unknown key '{part}'{_did_you_mean(part, names)}")
                tp = typing.get_type_hints(tp)[part]
            elif get_origin(tp) is dict:
                tp = get_args(tp)[1]
            else:
                raise ConfigError(_set_source(item), key, f"'{'.'.join(parts[:i])}' has no sub-keys")
            if i == len(parts) - 1:
                node[part] = value
            else:
                nxt = node.get(part)
                if not isinstance(nxt, dict):
                    nxt = {}
                    node[part] = nxt
                node = nxt
    return out


def build_with_overrides(cls: type, data: dict, overrides: typing.Iterable[str] | None,
                         source: str) -> Any:
    """:func:`apply_overrides` then :func:`build`; an error in a ``--set`` value blames it."""
    overrides = list(overrides or ())
    if not overrides:
        return build(cls, data, source)
    merged = apply_overrides(cls, data, overrides, source)
    try:
        return build(cls, merged, source)
    except ConfigError as exc:
        raise _blame_override(exc, overrides) from None


def _blame_override(exc: ConfigError, overrides: list[str]) -> ConfigError:
    """The ``--set`` that set the faulty key (the last one wins, as when applied), else the
    file's error with the overrides in effect named: a limit may clash with an overridden one."""
    for item in reversed(overrides):
        key = item.split("=", 1)[0].strip()
        if exc.key == key or exc.key.startswith((key + ".", key + "[")):
            return ConfigError(_set_source(item), exc.key, exc.detail)
    named = ", ".join(_set_source(item) for item in overrides)
    return ConfigError(exc.source, exc.key, f"{exc.detail} (with {named})")


def _strip_optional(tp: Any) -> Any:
    if get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        return args[0]
    return tp


def _deepcopy(d: Any) -> Any:
    if isinstance(d, dict):
        return {k: _deepcopy(v) for k, v in d.items()}
    if isinstance(d, list):
        return [_deepcopy(v) for v in d]
    return d


def to_plain(obj: Any) -> Any:
    """A dataclass tree as plain dicts/lists (for the resolved config in a run folder)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_plain(v) for k, v in obj.items()}
    return obj


def reference_rows(cls: type, prefix: str = "") -> list[tuple[str, str, str, str]]:
    """(key, type, default, doc) rows for the README's configuration reference."""
    rows = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        key = _join(prefix, f.name)
        tp = _strip_optional(hints[f.name])
        if isinstance(tp, type) and dataclasses.is_dataclass(tp):
            rows.append((key, "section", "", f.metadata.get("doc", "")))
            rows.extend(reference_rows(tp, key))
            continue
        if f.default is not MISSING:
            default = repr(f.default)
        elif f.default_factory is not MISSING:
            default = repr(to_plain(f.default_factory()))
        else:
            default = "(required)"
        rng = ""
        lo, hi = f.metadata.get("min"), f.metadata.get("max")
        if lo is not None or hi is not None:
            rng = f" [{'>' if f.metadata.get('exclusive_min') else '>='}{lo:g}" if lo is not None else " ["
            rng += f", <={hi:g}]" if hi is not None else "]"
        rows.append((key, _type_name(hints[f.name]), default, f.metadata.get("doc", "") + rng))
    return rows


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return " \\| ".join(map(str, get_args(tp)))
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in get_args(tp))
    if origin is tuple:
        return "list"
    if origin is dict:
        return "mapping"
    return getattr(tp, "__name__", str(tp))


__all__ = ["ConfigError", "FieldError", "apply_overrides", "build", "build_with_overrides",
           "dataclass", "read_yaml", "reference_rows", "spec", "to_plain"]
