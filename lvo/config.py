"""Typed configs: nested dataclasses filled from YAML, checked in one place.

A config schema is a dataclass whose fields carry their type, default and, where it has one,
their range and meaning::

    @dataclass(frozen=True)
    class TrackerConfig:
        min_inliers: Annotated[int, at_least(6, "PnP inliers for a tracked frame")] = 30

``load_config(path, Schema)`` reads a YAML file and returns a ``Schema`` instance: every key must
be a field of the schema, every value must match the field's annotated type (int, float, bool,
str, list/tuple, Optional, Literal or a nested dataclass) and lie in its range.
:func:`validate` applies the same checks to a config built in code.  Errors are
:class:`lvo.errors.InputError` naming the file and the dotted key.  :func:`to_yaml` writes a
config with each field's meaning as a comment (the shipped defaults files are made that way).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, cast, get_args, get_origin, get_type_hints

import yaml

from .errors import InputError

logger = logging.getLogger(__name__)

__all__ = [
    "Check",
    "at_least",
    "positive",
    "fraction",
    "doc",
    "from_dict",
    "validate",
    "to_dict",
    "to_yaml",
    "load_config",
    "Annotated",
]


@dataclass(frozen=True)
class Check:
    """A field's range (bounds that are None are not checked) and its one-line meaning."""

    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    doc: str = ""

    def violation(self, value: Any) -> str | None:
        """Why ``value`` is out of range, or None.  None values and non-numbers are not checked here."""
        if value is None or isinstance(value, (bool, str)):
            return None
        items = value if isinstance(value, (list, tuple)) else [value]
        for v in items:
            if not isinstance(v, (int, float)) or isinstance(v, bool):
                continue
            if not math.isfinite(v):
                return f"must be a finite number, got {value!r}"
            if self.gt is not None and not v > self.gt:
                return f"must be > {self.gt:g}, got {value!r}"
            if self.ge is not None and not v >= self.ge:
                return f"must be >= {self.ge:g}, got {value!r}"
            if self.lt is not None and not v < self.lt:
                return f"must be < {self.lt:g}, got {value!r}"
            if self.le is not None and not v <= self.le:
                return f"must be <= {self.le:g}, got {value!r}"
        return None


def at_least(lo: float, text: str = "") -> Check:
    return Check(ge=lo, doc=text)


def positive(text: str = "") -> Check:
    return Check(gt=0, doc=text)


def fraction(text: str = "") -> Check:
    return Check(ge=0, le=1, doc=text)


def doc(text: str) -> Check:
    """Only a meaning, no range (every finite value is accepted)."""
    return Check(doc=text)


def _split(tp: Any) -> tuple[Any, Check | None]:
    """``Annotated[T, Check(...)]`` -> ``(T, Check)``; anything else -> ``(tp, None)``."""
    if get_origin(tp) is Annotated:
        base, *extra = get_args(tp)
        checks = [e for e in extra if isinstance(e, Check)]
        return base, (checks[0] if checks else None)
    return tp, None


def _check(value: Any, tp: Any, key: str, source: str) -> Any:
    tp, check = _split(tp)
    value = _check_type(value, tp, key, source)
    if check is not None:
        why = check.violation(value)
        if why is not None:
            raise InputError(f"{key} {why}", source)
    return value


def _check_type(value: Any, tp: Any, key: str, source: str) -> Any:
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _check(value, a, key, source)
            except InputError as exc:
                errors.append(exc)
        raise errors[0] if errors else InputError(f"{key}: bad value {value!r}", source)
    if origin is Literal:
        if value not in get_args(tp):
            raise InputError(f"{key}: {value!r} is not one of {list(get_args(tp))}", source)
        return value
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise InputError(f"{key}: expected a list, got {type(value).__name__}", source)
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis and len(args) != len(value):
            raise InputError(f"{key}: expected {len(args)} values, got {len(value)}", source)
        item = args[0] if args else Any
        out = [_check(v, item, f"{key}[{i}]", source) for i, v in enumerate(value)]
        return out if origin is list else tuple(out)
    if origin is dict:
        if not isinstance(value, dict):
            raise InputError(f"{key}: expected a mapping, got {type(value).__name__}", source)
        return dict(value)
    if dataclasses.is_dataclass(tp):
        if isinstance(value, cast(type, tp)):  # tp is an annotation: a dataclass type, not an instance
            validate(value, source, prefix=key + ".")
            return value
        if not isinstance(value, dict):
            raise InputError(f"{key}: expected a mapping, got {type(value).__name__}", source)
        return from_dict(tp, value, source, prefix=key + ".")
    if tp is bool:
        if not isinstance(value, bool):
            raise InputError(f"{key}: expected true/false, got {value!r}", source)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"{key}: expected an integer, got {value!r}", source)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"{key}: expected a number, got {value!r}", source)
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise InputError(f"{key}: expected a string, got {value!r}", source)
        return value
    return value


def _hints(cls) -> dict[str, Any]:
    return get_type_hints(cls, include_extras=True)


def from_dict(cls, data: dict, source: str = "<config>", prefix: str = ""):
    """Build dataclass ``cls`` from ``data``; unknown keys, wrong types and out-of-range values raise
    InputError (the message names ``source`` and the dotted key)."""
    if not isinstance(data, dict):
        raise InputError(f"{prefix.rstrip('.') or 'config'}: expected a mapping", source)
    hints = _hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise InputError(f"unknown key {prefix}{unknown[0]} (known: {', '.join(sorted(names))})", source)
    kwargs = {k: _check(v, hints[k], prefix + k, source) for k, v in data.items()}
    obj = cls(**kwargs)
    # the defaults of the fields not given are checked too (a schema may hold a bad default)
    validate(obj, source, prefix)
    return obj


def validate(obj, source: str = "<config>", prefix: str = "") -> None:
    """Check every field of dataclass instance ``obj`` (types and ranges, nested sections too)."""
    hints = _hints(type(obj))
    for f in dataclasses.fields(obj):
        _check(getattr(obj, f.name), hints[f.name], prefix + f.name, source)


def to_dict(obj) -> dict:
    return dataclasses.asdict(obj)


def _field_doc(cls, name: str) -> str:
    _, check = _split(_hints(cls)[name])
    return "" if check is None else check.doc


def _yaml_scalar(v: Any) -> str:
    if isinstance(v, tuple):
        v = list(v)
    return yaml.safe_dump(v, default_flow_style=True, width=1000).replace("\n...\n", "").strip()


def to_yaml(obj, header: str = "") -> str:
    """YAML text of config ``obj``: every field, sections nested, each field's meaning as a comment."""
    lines = [f"# {h}" if h else "#" for h in header.splitlines()]

    def emit(o, indent: str) -> None:
        cls = type(o)
        scalars = [f for f in dataclasses.fields(o) if not dataclasses.is_dataclass(getattr(o, f.name))]
        sections = [f for f in dataclasses.fields(o) if dataclasses.is_dataclass(getattr(o, f.name))]
        width = max((len(indent) + len(f.name) + 2 + len(_yaml_scalar(getattr(o, f.name))) for f in scalars), default=0)
        for f in scalars:
            text = f"{indent}{f.name}: {_yaml_scalar(getattr(o, f.name))}"
            note = _field_doc(cls, f.name)
            lines.append(f"{text.ljust(width)}  # {note}" if note else text)
        for f in sections:
            note = _field_doc(cls, f.name)
            lines.append(f"{indent}{f.name}:" + (f"  # {note}" if note else ""))
            emit(getattr(o, f.name), indent + "  ")

    emit(obj, "")
    return "\n".join(lines) + "\n"


def load_config(path: str | Path, cls):
    path = Path(path)
    if not path.is_file():
        raise InputError("config file not found", path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        raise InputError(
            f"not valid YAML: {getattr(exc, 'problem', exc)}", path, None if mark is None else mark.line + 1
        ) from None
    return from_dict(cls, data, str(path))
