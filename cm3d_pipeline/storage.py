"""Where files live: a local path or any fsspec URL (s3://bucket/prefix, gs://..., memory://), as one path type.

Local locations stay `pathlib.Path`. A URL becomes a `upath.UPath` over its fsspec filesystem
(s3fs for s3://, which honours the standard AWS variables, AWS_ENDPOINT_URL included), with the
same path API: `/`, `.name`, `.stem`, `.exists()`, `.iterdir()`, `.open("rb")` (seekable, read
by range requests). Object stores have no rename, so a remote write goes to a local temporary
file first and is uploaded in one PUT: the object under its final key is whole or absent.
Listings are never cached, because other processes (steps, sensors) write the same prefixes.
"""

from __future__ import annotations

import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Union

from cm3d_pipeline.errors import Cm3dError

_URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.\-]*://")
# Filesystems whose directory listings fsspec caches per process; a stale listing would hide
# files another step wrote since.
_NO_LISTINGS_CACHE = {"s3": {"use_listings_cache": False}, "s3a": {"use_listings_cache": False},
                      "gs": {"use_listings_cache": False}, "gcs": {"use_listings_cache": False}}
# Remote files are read in blocks of this size, the most recent READ_CACHE_BLOCKS kept (an LRU
# block cache: the MCAP reader jumps between the summary at the end and the chunks it needs), so
# a keyframe costs a few range requests, not the whole file.
READ_BLOCK_BYTES = 1024 * 1024
READ_CACHE_BLOCKS = 32

StoragePath = Union[Path, Any]  # pathlib.Path, or upath.UPath for URLs


class StorageError(Cm3dError):
    """A storage URL cannot be opened (unknown scheme, missing fsspec backend, bad credentials)."""


def is_url(location: object) -> bool:
    """Whether `location` is a URL (`scheme://...`) rather than a local path (file:// counts as local)."""
    text = str(location)
    return bool(_URL.match(text)) and not text.startswith("file://")


def as_path(location: str | os.PathLike) -> StoragePath:
    """A local `Path` (user-expanded) for a path or file:// URL, a `UPath` for any other URL.

    Raises:
        StorageError: the URL's scheme has no fsspec backend installed (e.g. s3:// without s3fs).
    """
    if isinstance(location, Path):
        return location
    if not isinstance(location, str) and is_remote(location):
        return location
    text = str(location)
    if text.startswith("file://"):
        return Path(text[len("file://"):])
    if not is_url(text):
        return Path(text).expanduser()
    from upath import UPath

    scheme = text.split("://", 1)[0].lower()
    try:
        return UPath(text, **_NO_LISTINGS_CACHE.get(scheme, {}))
    except (ImportError, ValueError) as exc:
        hint = " (pip install 'cm3d[s3]')" if scheme in ("s3", "s3a") else ""
        raise StorageError(f"{text}: cannot open this storage URL{hint}: {exc}") from exc


def is_remote(path: object) -> bool:
    """Whether a path from `as_path` lives on a remote filesystem (not a plain local Path)."""
    return not isinstance(path, (Path, str))


def write_whole(path: StoragePath, write: Callable[[Path], Any]) -> StoragePath:
    """Upload what `write(local_tmp)` produces to the remote `path` whole; nothing is left on failure.

    One PUT, or for big files a multipart upload, which object stores also show only once complete.
    """
    with tempfile.TemporaryDirectory(prefix="cm3d-upload-") as tmpdir:
        tmp = Path(tmpdir) / path.name
        write(tmp)
        path.fs.put_file(str(tmp), path.path)
    return path


def open_for_reading(path: StoragePath):
    """A seekable binary file; remote files are read by range requests of READ_BLOCK_BYTES."""
    if not is_remote(path):
        return open(path, "rb")
    return path.fs.open(path.path, "rb", block_size=READ_BLOCK_BYTES, cache_type="blockcache",
                        cache_options={"maxblocks": READ_CACHE_BLOCKS})


@dataclass(frozen=True)
class Entry:
    """One listing entry: a child of a directory."""

    path: StoragePath
    is_dir: bool
    size: int
    version: str  # size plus mtime (local) or ETag (object stores): changes when the content does


def _local_version(stat: os.stat_result) -> str:
    return f"{stat.st_size}-{stat.st_mtime_ns}"


def _remote_size_and_version(info: dict) -> tuple[int, str]:
    """An object's size and version (size plus ETag, else another change marker the backend lists)."""
    size = int(info.get("size") or 0)
    tag = info.get("ETag") or info.get("etag") or info.get("md5") or info.get("LastModified") or info.get("mtime") or ""
    return size, f"{size}-{str(tag).strip(chr(34))}"


def list_dir(directory: StoragePath) -> list[Entry]:
    """The children of a directory, sorted by name, in one listing call (empty when it does not exist)."""
    if not is_remote(directory):
        if not directory.is_dir():
            return []
        entries = []
        with os.scandir(directory) as it:
            for e in it:
                is_dir = e.is_dir()
                stat = e.stat()
                entries.append(Entry(directory / e.name, is_dir, 0 if is_dir else stat.st_size, _local_version(stat)))
        return sorted(entries, key=lambda e: e.path.name)
    fs = directory.fs
    try:
        infos = fs.ls(directory.path, detail=True)
    except FileNotFoundError:
        return []
    entries = []
    for info in infos:
        name = info["name"].rstrip("/").rsplit("/", 1)[-1]
        if info["name"].rstrip("/") == directory.path.rstrip("/"):
            continue  # some backends list the directory itself
        is_dir = info.get("type") == "directory"
        size, version = _remote_size_and_version(info)
        entries.append(Entry(directory / name, is_dir, size, version))
    return sorted(entries, key=lambda e: e.path.name)


def file_version(path: StoragePath) -> str:
    """What identifies one version of a file, as `list_dir` gives it (size plus mtime or ETag)."""
    if not is_remote(path):
        return _local_version(os.stat(path))
    return _remote_size_and_version(path.fs.info(path.path))[1]


def exists_dir(directory: StoragePath) -> bool:
    """Whether a directory (or, on an object store, a non-empty prefix or bucket) exists."""
    if not is_remote(directory):
        return directory.is_dir()
    try:
        return bool(directory.fs.isdir(directory.path))
    except (FileNotFoundError, PermissionError):
        return False


def existing_with_suffixes(stem: StoragePath, suffixes: tuple[str, ...]) -> list[StoragePath]:
    """Which of `stem` + each suffix exist, in `suffixes` order; on object stores one prefix listing."""
    candidates = [stem.with_suffix(s) for s in suffixes]
    if not is_remote(stem):
        return [c for c in candidates if c.exists()]
    fs, parent = stem.fs, stem.parent.path
    try:
        keys = fs.find(parent, prefix=f"{stem.name}.", maxdepth=1)  # s3fs, gcsfs: a ListObjects with Prefix
    except TypeError:  # a backend without `prefix`
        keys = fs.glob(f"{stem.path}.*")
    except FileNotFoundError:
        return []
    names = {k.rstrip("/").rsplit("/", 1)[-1] for k in keys}
    return [c for c in candidates if c.name in names]


# OSErrors that say something about the data, not the network: retrying cannot help.
_PERMANENT_OS_ERRORS = (FileNotFoundError, FileExistsError, PermissionError, IsADirectoryError, NotADirectoryError)


def is_transient(exc: BaseException) -> bool:
    """True when `exc`, or an error it was raised from, is an I/O error worth retrying (a dropped
    connection, a timeout, an object store's 5xx or throttling as fsspec raises them), not a missing
    or forbidden file nor bad data."""
    seen: set[int] = set()
    current: BaseException | None = exc
    while current is not None and id(current) not in seen:
        seen.add(id(current))
        if isinstance(current, OSError) and not isinstance(current, _PERMANENT_OS_ERRORS):
            return True
        current = current.__cause__ or current.__context__
    return False
