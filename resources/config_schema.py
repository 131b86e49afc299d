"""Dagster config classes mirroring the library's frozen-dataclass configs, for typed resource fields.

`overrides_class(LabelingConfig)` is a nested `dg.Config` with one optional field per dataclass
field (None keeps the preset's value) and one nested class per nested dataclass, so the launchpad
and `dagster asset materialize --config` show and check every labeling and training setting by
name and type instead of taking a JSON string. The library's codec (cm3d_pipeline.config_codec)
still owns the values: `dotted` turns a filled-in class back into the dotted overrides it applies,
and `from_dotted` checks dotted overrides against a config before filling a class in, so every
error keeps naming the config's field. Literal choices are plain strings here (Dagster's config
types have no literal) and are checked by the config itself.
"""

from __future__ import annotations

import dataclasses
import re
import types
import typing
from functools import cache
from typing import Any, Literal, Optional, Union

import dagster as dg
import pydantic

from cm3d_pipeline.config_codec import field_hints, to_plain

_SCALARS = (bool, int, float, str)


@cache
def overrides_class(cls: type) -> type[dg.Config]:
    """The Dagster config class of config dataclass `cls` (named `<cls>Overrides`), built once per class.

    Raises:
        TypeError: a field's type has no Dagster config type (a union, an optional, a mixed tuple).
    """
    docs = _attribute_docs(cls)
    fields: dict[str, Any] = {}
    for name, hint in field_hints(cls).items():
        if dataclasses.is_dataclass(hint):
            nested = overrides_class(hint)
            fields[name] = (nested, pydantic.Field(default_factory=nested, description=docs.get(name)))
        else:
            annotation = _annotation(hint, f"{cls.__name__}.{name}")
            fields[name] = (Optional[annotation], pydantic.Field(default=None, description=_describe(docs.get(name), hint)))
    return pydantic.create_model(f"{cls.__name__.removesuffix('Config')}Overrides", __base__=dg.Config,
                                 __doc__=f"Overrides of {cls.__name__}: a field left empty keeps the preset's value.",
                                 **fields)


def dotted(overrides: dg.Config) -> dict[str, Any]:
    """The dotted overrides a filled-in overrides class holds, e.g. {"nms.enabled": False} (set fields only)."""
    out: dict[str, Any] = {}
    for name in type(overrides).model_fields:
        value = getattr(overrides, name)
        if isinstance(value, dg.Config):
            out.update({f"{name}.{k}": v for k, v in dotted(value).items()})
        elif value is not None:
            out[name] = value
    return out


def from_dotted(cls: type[dg.Config], base: Any, overrides: dict[str, Any]) -> dg.Config:
    """The overrides class `cls` filled in with dotted `overrides`, checked against config `base` first.

    A path into a dict field ("motion.max_speed_mps.car") sets the whole field to the base's dict
    with that entry changed, so the class holds exactly the config the codec would build.

    Raises:
        ConfigValueError (the config's own subclass): a path that names no field, or a bad value.
    """
    config = base.with_overrides(**overrides)
    nested: dict[str, Any] = {}
    for key in overrides:
        path = _field_path(cls, key.split("."))
        node = nested
        for part in path[:-1]:
            node = node.setdefault(part, {})
        value: Any = config
        for part in path:
            value = getattr(value, part)
        node[path[-1]] = to_plain(value)
    return cls.model_validate(nested)


def _field_path(cls: type[dg.Config], parts: list[str]) -> list[str]:
    """The leading parts of a dotted path that name a field of `cls` (a dict field ends the path)."""
    path: list[str] = []
    for part in parts:
        path.append(part)
        field_type = cls.model_fields[part].annotation
        if not (isinstance(field_type, type) and issubclass(field_type, dg.Config)):
            return path
        cls = field_type
    return path


def _annotation(hint: Any, where: str) -> Any:
    """The Dagster-config annotation of a dataclass field's type hint."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint in _SCALARS:
        return hint
    if origin is Literal and all(isinstance(a, str) for a in args):
        return str
    if origin is tuple:
        items = {a for a in args if a is not Ellipsis}
        if len(items) == 1:
            return list[_annotation(items.pop(), where)]
    if origin is dict and len(args) == 2 and args[0] is str:
        return dict[str, _annotation(args[1], where)]
    if origin in (Union, types.UnionType):
        raise TypeError(f"{where}: optional or union fields have no overrides field (None means 'keep')")
    raise TypeError(f"{where}: no Dagster config type for {hint!r}")


def _describe(doc: str | None, hint: Any) -> str | None:
    """The field's docstring line, with a Literal's choices (Dagster shows a plain string field)."""
    if typing.get_origin(hint) is Literal:
        choices = "one of " + ", ".join(repr(a) for a in typing.get_args(hint))
        return f"{doc} ({choices})" if doc else choices
    return doc


def _attribute_docs(cls: type) -> dict[str, str]:
    """Field name -> its text in the class docstring's Attributes section (Google style)."""
    lines = (cls.__doc__ or "").splitlines()
    docs: dict[str, str] = {}
    current: list[str] = []
    inside, indent = False, None
    for line in lines:
        if line.strip() == "Attributes:":
            inside = True
            continue
        if not inside or not line.strip():
            continue
        width = len(line) - len(line.lstrip())
        match = re.match(r"\s*([\w, ]+):\s+(.*)", line)
        if match and (indent is None or width == indent):
            indent = width
            current = [n.strip() for n in match.group(1).split(",")]
            for name in current:
                docs[name] = match.group(2).strip()
        elif indent is not None and width > indent:
            for name in current:
                docs[name] += " " + line.strip()
        elif indent is not None:
            break
    return docs
