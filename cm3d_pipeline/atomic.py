"""Atomic file writes: write a temporary file beside the target, then rename it into place.

Readers see the old file or the new one, never half a file, and a failed write leaves the old
one. The temporary name honours the umask (unlike tempfile.mkstemp's 0600), so the renamed file
gets the usual permissions. A remote target (an fsspec URL path, cm3d_pipeline.storage) is
uploaded whole in one request instead: the object under its final key is whole or absent.
"""

from __future__ import annotations

import json
import os
import secrets
from pathlib import Path
from typing import Any, Callable


def temporary_path(path: Path) -> Path:
    """A unique hidden `.partial` name in the same folder as `path`."""
    return path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.partial")


def atomic_write(path: str | Path, write: Callable[[Path], Any]) -> Path:
    """Call `write(tmp_path)` to produce the file, then rename (or upload) it to `path`; return `path`."""
    from cm3d_pipeline.storage import as_path, is_remote, write_whole

    path = as_path(path)
    if is_remote(path):
        return write_whole(path, write)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(path)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write a text file atomically (UTF-8)."""
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def atomic_write_json(path: str | Path, doc: Any, *, indent: int | None = 2) -> Path:
    """Write JSON atomically; NaN is refused (write None instead)."""
    return atomic_write_text(path, json.dumps(doc, indent=indent, allow_nan=False) + "\n")
