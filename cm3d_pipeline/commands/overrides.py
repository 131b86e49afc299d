"""`--set`, one syntax for every command that takes config overrides (`cm3d label`, `cm3d train`).

Each `--set` is FIELD=JSON (`--set nms.enabled=false`, `--set 'grid.pillar_size_m=[0.25,0.25]'`;
a value that is not JSON is taken as a string) or a JSON object of such fields
(`--set '{"nms.enabled": false}'`); it repeats, later ones winning.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from cm3d_pipeline.errors import Cm3dError


def add_set_argument(parser: argparse.ArgumentParser, example: str) -> None:
    """Register the repeatable `--set` option (dest `overrides`); `example` is a FIELD=JSON of this command's config."""
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=JSON",
                        help=f"override one dotted config field, e.g. --set {example} (repeatable; a JSON object "
                             "of dotted fields is read too)")


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """The dotted overrides of a list of `--set` values.

    Raises:
        Cm3dError: a value is neither FIELD=JSON nor a JSON object, naming it.
    """
    overrides: dict[str, Any] = {}
    for item in items:
        text = item.strip()
        if text.startswith("{"):
            try:
                doc = json.loads(text)
            except ValueError as exc:
                raise Cm3dError(f"--set {item!r} is not a JSON object: {exc}") from exc
            if not isinstance(doc, dict):
                raise Cm3dError(f"--set {item!r} is not a JSON object")
            overrides.update(doc)
            continue
        key, sep, value = text.partition("=")
        if not sep or not key.strip():
            raise Cm3dError(f"--set {item!r}: expected FIELD=JSON (e.g. nms.enabled=false) or a JSON object")
        try:
            overrides[key.strip()] = json.loads(value)
        except ValueError:
            overrides[key.strip()] = value
    return overrides
