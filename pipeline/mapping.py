"""Plain mappings (YAML, JSON) <-> frozen dataclasses, checked against the type hints.

One converter serves params (`pipeline.config`, errors are `ConfigError`) and on-disk
records (`pipeline.records`, errors are `FormatError`): unknown keys at any depth and
values of the wrong type are errors naming the full key path, e.g. `params
cluster.hdbscan.min_samples: expected an integer, got '3' (str)`.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping
from enum import Enum
from pathlib import Path
from typing import Any, TypeVar, Union

from pipeline.errors import PipelineError

T = TypeVar("T")
ErrorType = type[PipelineError]


_HINTS: dict[Any, dict[str, Any]] = {}


def hints(cls: Any) -> dict[str, Any]:
    """Resolved type hints of a dataclass (postponed annotations included), cached."""
    if cls not in _HINTS:
        _HINTS[cls] = typing.get_type_hints(cls)
    return _HINTS[cls]


def field_names(cls: Any) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls))


def _describe(value: Any) -> str:
    return f"{value!r} ({type(value).__name__})"


def convert(value: Any, hint: Any, where: str, error: ErrorType) -> Any:
    """`value` as the type `hint` describes, or `error` naming `where`."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if hint is Any:
        return value
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        if len(options) == 1:
            return convert(value, options[0], where, error)
        for option in options:  # e.g. `str | int`: the first that fits
            try:
                return convert(value, option, where, error)
            except PipelineError:
                continue
        raise error(f"{where}: {_describe(value)} is none of {', '.join(map(_name, options))}")
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return value if isinstance(value, hint) else build(hint, value, where, error)
    if isinstance(hint, type) and issubclass(hint, Enum):
        choices = [m.value for m in hint]
        if isinstance(value, hint):
            return value
        if value in choices:
            return hint(value)
        raise error(f"{where}: {_describe(value)} is not one of {', '.join(map(str, choices))}")
    if hint is bool:
        if isinstance(value, bool):
            return value
        raise error(f"{where}: expected true or false, got {_describe(value)}")
    if hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise error(f"{where}: expected an integer, got {_describe(value)}")
    if hint is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        raise error(f"{where}: expected a number, got {_describe(value)}")
    if hint is str:
        if isinstance(value, str):
            return value
        raise error(f"{where}: expected a string, got {_describe(value)}")
    if hint is Path:
        if isinstance(value, str | Path):
            return Path(value)
        raise error(f"{where}: expected a path, got {_describe(value)}")
    if origin in (tuple, list):
        if not isinstance(value, list | tuple):
            raise error(f"{where}: expected a list, got {_describe(value)}")
        if origin is tuple and not (len(args) == 2 and args[1] is Ellipsis):
            if len(value) != len(args):
                raise error(f"{where}: expected {len(args)} values, got {len(value)}")
            return tuple(convert(v, a, f"{where}[{i}]", error) for i, (v, a) in enumerate(zip(value, args,
                                                                                              strict=True)))
        item = args[0] if args else Any
        items = [convert(v, item, f"{where}[{i}]", error) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin in (dict, Mapping):
        if not isinstance(value, Mapping):
            raise error(f"{where}: expected a mapping, got {_describe(value)}")
        key_hint, value_hint = args if args else (Any, Any)
        return {convert(k, key_hint, f"{where} key", error): convert(v, value_hint, f"{where}.{k}", error)
                for k, v in value.items()}
    raise TypeError(f"pipeline.mapping cannot convert to {hint!r} (at {where})")  # a programming error


def _name(hint: Any) -> str:
    return getattr(hint, "__name__", str(hint))


def build(cls: type[T], data: Any, where: str, error: ErrorType) -> T:
    """An instance of dataclass `cls` from a mapping; missing keys take the defaults."""
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise error(f"{where}: expected a mapping, got {_describe(data)}")
    known = field_names(cls)
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise error(f"{where}.{unknown[0]}: unknown key; known keys: {', '.join(known)}")
    field_hints = hints(cls)
    values = {key: convert(value, field_hints[key], f"{where}.{key}", error) for key, value in data.items()}
    missing = [f.name for f in dataclasses.fields(cls) if f.name not in values  # type: ignore[arg-type]
               and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    if missing:
        raise error(f"{where}.{missing[0]}: required key is missing")
    try:
        return cls(**values)
    except (ValueError, PipelineError) as err:  # __post_init__ checks of value ranges
        raise error(f"{where}: {err}") from err


def plain(obj: Any) -> Any:
    """JSON-ready form: dataclasses to dicts, enums to values, tuples to lists, paths to str."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Enum):
        return obj.value
    if isinstance(obj, Mapping):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [plain(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


def with_changes(obj: T, where: str, error: ErrorType, **changes: Any) -> T:
    """`dataclasses.replace` that type-checks the new values like `build`."""
    field_hints = hints(type(obj))
    checked: dict[str, Any] = {}
    for key, value in changes.items():
        if key not in field_hints:
            raise error(f"{where}.{key}: unknown key; known keys: {', '.join(field_names(type(obj)))}")
        checked[key] = convert(value, field_hints[key], f"{where}.{key}", error)
    try:
        return dataclasses.replace(obj, **checked)  # type: ignore[type-var]
    except (ValueError, PipelineError) as err:
        raise error(f"{where}: {err}") from err

