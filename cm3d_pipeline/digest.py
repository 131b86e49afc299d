"""Stable content digests: what a stored value or a setting is, as a short hex string.

Used for data versions (a per-frame partition's version folds in its code version, its
settings and its content) and for the identity of model weights.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa


def json_digest(obj: Any, length: int = 16) -> str:
    """sha256 of the canonical JSON of `obj` (sorted keys), first `length` hex digits."""
    text = json.dumps(obj, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:length]


def _update(h: "hashlib._Hash", value: Any) -> None:
    if isinstance(value, pa.Table):  # the IPC stream, which writes sliced tables without their parents' rows
        sink = pa.BufferOutputStream()
        with pa.ipc.new_stream(sink, value.schema) as writer:
            writer.write_table(value)
        h.update(sink.getvalue())
    elif isinstance(value, np.ndarray):
        h.update(f"{value.dtype}{value.shape}".encode())
        h.update(np.ascontiguousarray(value).tobytes())
    else:
        h.update(json.dumps(value, sort_keys=True, default=str).encode())


def content_digest(values: dict[str, Any], length: int = 16) -> str:
    """sha256 over a {key: table | array | JSON value} dict in key order."""
    h = hashlib.sha256()
    for key in sorted(values):
        h.update(str(key).encode())
        _update(h, values[key])
    return h.hexdigest()[:length]


def path_identity(path: str) -> dict[str, Any]:
    """What identifies model weights without reading them: each file's relative name and size.

    A path that does not exist (a hub id) is identified by the string itself.
    """
    p = Path(path).expanduser()
    if not path or not p.exists():
        return {"id": path}
    if p.is_file():
        return {"file": p.name, "bytes": p.stat().st_size}
    files = sorted(f for f in p.rglob("*") if f.is_file() and not f.name.startswith("."))
    return {"dir": p.name, "files": {os.path.relpath(f, p): f.stat().st_size for f in files[:200]}}
