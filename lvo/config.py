"""Typed configs: nested dataclasses filled from YAML, with unknown keys and wrong types refused.

``load_config(path, Schema)`` reads a YAML file and returns a ``Schema`` instance; every key
must be a field of the schema, and every value must match the field's annotated type
(int, float, bool, str, list[...], Optional, Literal or a nested dataclass).  Errors are
:class:`lvo.errors.InputError` naming the file and the dotted key.
"""
from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Any, Literal, get_args, get_origin, get_type_hints

import yaml

from .errors import InputError


def _check(value: Any, tp: Any, key: str, source: str):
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
        (item,) = get_args(tp)[:1] or (Any,)
        out = [_check(v, item, f"{key}[{i}]", source) for i, v in enumerate(value)]
        return out if origin is list else tuple(out)
    if origin is dict:
        if not isinstance(value, dict):
            raise InputError(f"{key}: expected a mapping, got {type(value).__name__}", source)
        return dict(value)
    if dataclasses.is_dataclass(tp):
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


def from_dict(cls, data: dict, source: str = "<config>", prefix: str = ""):
    """Build dataclass ``cls`` from ``data``; unknown keys and wrong types raise InputError."""
    if not isinstance(data, dict):
        raise InputError(f"{prefix or 'config'}: expected a mapping", source)
    hints = get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise InputError(f"unknown key {prefix}{unknown[0]} (known: {', '.join(sorted(names))})", source)
    kwargs = {k: _check(v, hints[k], prefix + k, source) for k, v in data.items()}
    return cls(**kwargs)


def to_dict(obj) -> dict:
    return dataclasses.asdict(obj)


def load_config(path: str | Path, cls):
    path = Path(path)
    if not path.is_file():
        raise InputError("config file not found", path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        raise InputError(f"not valid YAML: {getattr(exc, 'problem', exc)}", path,
                         None if mark is None else mark.line + 1) from None
    return from_dict(cls, data, str(path))
