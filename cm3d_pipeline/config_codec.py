"""One codec for the frozen-dataclass configs (labeling, training, synthetic world): plain JSON
in and out, dotted overrides, and errors that name the config, the field and the value.

Values follow the fields' type hints: nested config dataclasses, tuples (also of tuples or of
dataclasses), dicts and optionals are rebuilt from JSON lists and objects; an infinite float is
written as the string "inf" / "-inf" (JSON has no infinity) and read back. The dataclasses
validate their own ranges in `__post_init__`; the codec only checks shape and names.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from functools import cache
from importlib import resources
from typing import Any, TypeVar, Union

from cm3d_pipeline.errors import ConfigValueError

C = TypeVar("C")


def to_plain(value: Any) -> Any:
    """A config (or any part of one) as JSON types: dataclasses and dicts as objects, tuples as lists."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {k: to_plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_plain(v) for v in value]
    if isinstance(value, float) and math.isinf(value):
        return "inf" if value > 0 else "-inf"
    return value


def from_plain(cls: type[C], data: Any, error: type[ConfigValueError], where: str = "") -> C:
    """The config `cls` from what `to_plain` wrote; fields left out keep their defaults.

    Raises:
        `error`: `data` is not an object, names an unknown field, or a value has the wrong shape
            (or is out of range: the dataclass's own checks).
    """
    if not isinstance(data, dict):
        raise error(where.rstrip(".") or cls.__name__, data, "must be an object")
    hints = field_hints(cls)
    unknown = sorted(set(data) - set(hints))
    if unknown:
        raise error(f"{where}{unknown[0]}", data[unknown[0]], "unknown field")
    kwargs = {key: _decode(hints[key], value, error, f"{where}{key}") for key, value in data.items()}
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise error(where.rstrip(".") or cls.__name__, data, f"malformed ({exc})") from exc


def with_overrides(config: C, error: type[ConfigValueError], **dotted: Any) -> C:
    """A copy of `config` with dotted fields replaced, e.g. `**{"nms.enabled": False}` (any depth).

    Raises:
        `error`: a path that names no field, or a value the config refuses.
    """
    data = to_plain(config)
    for key, value in dotted.items():
        node, parts = data, key.split(".")
        for part in parts[:-1]:
            if not isinstance(node.get(part), dict):
                raise error(key, value, "unknown field")
            node = node[part]
        if parts[-1] not in node:
            raise error(key, value, "unknown field")
        node[parts[-1]] = to_plain(value)
    return from_plain(type(config), data, error)


@cache
def field_hints(cls: type) -> dict[str, Any]:
    """Field name -> resolved type hint, for the init fields of a config dataclass."""
    resolved = typing.get_type_hints(cls)
    return {f.name: resolved[f.name] for f in dataclasses.fields(cls) if f.init}


def _decode(hint: Any, value: Any, error: type[ConfigValueError], where: str) -> Any:
    """`value` (JSON types) as the type `hint` describes."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        return _decode(options[0], value, error, where) if len(options) == 1 else value
    if dataclasses.is_dataclass(hint):
        return from_plain(hint, value, error, f"{where}.")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise error(where, value, "must be a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_decode(args[0], v, error, f"{where}[{i}]") for i, v in enumerate(value))
        if args and len(args) != len(value):
            raise error(where, value, f"must have {len(args)} values")
        return tuple(_decode(a, v, error, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value))) if args else tuple(value)
    if origin is dict:
        if not isinstance(value, dict):
            raise error(where, value, "must be an object")
        kind = args[1] if len(args) == 2 else Any
        return {k: _decode(kind, v, error, f"{where}.{k}") for k, v in value.items()}
    if hint is float and value in ("inf", "-inf"):
        return float(value)
    return value


def preset_names(folder: str) -> list[str]:
    """Names of the JSON presets shipped in `cm3d_pipeline/data/<folder>/`."""
    files = resources.files("cm3d_pipeline.data").joinpath(folder)
    return sorted(p.name[: -len(".json")] for p in files.iterdir() if p.name.endswith(".json"))


def preset_overrides(folder: str, name: str, error: type[ConfigValueError], what: str = "preset") -> dict[str, Any]:
    """The overrides a shipped preset file holds (its `_doc` dropped).

    Raises:
        error: an unknown preset name (naming the available ones), or a file that is not a JSON object.
    """
    available = preset_names(folder)
    if name not in available:
        raise error(what, name, f"unknown preset; available: {', '.join(available)}")
    overrides = json.loads(resources.files("cm3d_pipeline.data").joinpath(folder).joinpath(f"{name}.json").read_text())
    if not isinstance(overrides, dict):
        raise error(f"{what} {name}.json", overrides, "must be a JSON object")
    overrides.pop("_doc", None)
    return overrides
