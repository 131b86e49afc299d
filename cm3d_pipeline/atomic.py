"""Atomic file writes: write a temporary file beside the target, then rename it into place.

Readers see the old file or the new one, never half a file, and a failed write leaves the old
one. A writer killed outright (kill -9, OOM) leaves its temporary behind; the next write of the
same file on the same host removes it. The temporary name honours the umask (unlike tempfile.mkstemp's 0600), so the renamed file
gets the usual permissions. A remote target (an fsspec URL path, cm3d_pipeline.storage) is
uploaded whole in one request instead: the object under its final key is whole or absent.
"""

from __future__ import annotations

import glob
import json
import os
import secrets
import socket
from pathlib import Path
from typing import Any, Callable


_HOST = socket.gethostname().replace("/", "_") or "host"


def temporary_path(path: Path) -> Path:
    """A unique hidden name in the same folder as `path`: `.<name>.<host>.<pid>.<random>.partial`."""
    return path.with_name(f".{path.name}.{_HOST}.{os.getpid()}.{secrets.token_hex(4)}.partial")


def remove_stale_partials(path: Path) -> int:
    """Delete the temporaries of `path` that a killed writer on this host left (its process is gone).

    A writer on another host (a shared volume) is never touched: its PID means nothing here.
    Returns how many were removed.
    """
    prefix = f".{path.name}."
    removed = 0
    for tmp in path.parent.glob(f"{glob.escape(prefix)}*.partial"):
        parts = tmp.name[len(prefix):].rsplit(".", 3)  # host (may hold dots), pid, random, "partial"
        if len(parts) == 4 and parts[0] == _HOST and parts[1].isdigit() and not _alive(int(parts[1])):
            tmp.unlink(missing_ok=True)
            removed += 1
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def atomic_write(path: str | Path, write: Callable[[Path], Any]) -> Path:
    """Call `write(tmp_path)` to produce the file, then rename (or upload) it to `path`; return `path`."""
    from cm3d_pipeline.storage import as_path, is_remote, write_whole

    path = as_path(path)
    if is_remote(path):
        return write_whole(path, write)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_partials(path)  # a killed earlier writer's leftovers (kill -9 runs no cleanup)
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
