"""The label store: one file per (asset, scene, frame), written atomically.

Layout: `<root>/<asset>/<scene>/<frame>.<ext>` for per-frame values and
`<root>/<asset>/<scene>/scene.<ext>` for scene-level values, `<root>/<asset>/all.<ext>` for
unpartitioned ones. Arrow tables are Parquet, dicts and lists JSON, numpy arrays .npy, bytes
.bin. Model stages read labels here directly instead of through thousands of IO-manager loads.
The root may be a local folder or an fsspec URL (s3://bucket/labels, cm3d_pipeline.storage);
each value is one file or object, written whole or not at all.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cm3d_pipeline.atomic import atomic_write
from cm3d_pipeline.errors import Cm3dError
from cm3d_pipeline.failures import FrameFailure
from cm3d_pipeline.paths import SCENE_NAME_RULE, valid_scene_name
from cm3d_pipeline.storage import StoragePath, as_path, existing_with_suffixes, is_remote, list_dir, open_for_reading

SCENE_LEVEL = "scene"
UNPARTITIONED = "all"
_EXTENSIONS = (".parquet", ".json", ".npy", ".bin")


class LabelStoreError(Cm3dError):
    """A stored value is missing, unreadable, or of a type the store cannot write."""


def _write_json(obj: Any, tmp: Path) -> None:
    tmp.write_text(json.dumps(obj, indent=1, default=_json_default))


def _write_npy(array: np.ndarray, tmp: Path) -> None:
    with open(tmp, "wb") as f:
        np.save(f, array, allow_pickle=False)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def read_parquet(path: StoragePath) -> pa.Table:
    """A Parquet file as a table whose memory Arrow owns, so that no Arrow thread frees Python objects.

    Arrow reads ahead on its own I/O threads and releases those buffers later, on those threads.
    A buffer that wraps Python memory (a Python file object's reads, `bytes`) needs the GIL to be
    released, and one released while the interpreter shuts down aborts the process (SIGABRT at
    exit, apache/arrow#34314; also with pre_buffer=False). So a local file is opened natively and
    a remote one is read whole (label files are small: one request) and copied into Arrow memory.
    """
    if not is_remote(path):
        with pa.OSFile(str(path), "rb") as f:
            return _read_whole(f)
    with open_for_reading(path) as f:
        data = f.read()
    sink = pa.BufferOutputStream()
    sink.write(data)
    return _read_whole(pa.BufferReader(sink.getvalue()))


def _read_whole(source: pa.NativeFile) -> pa.Table:
    """Every row group of one small Parquet file, on this thread: a label file is a few kB, where
    `pq.read_table`'s dataset discovery and thread hand-offs cost more than the read (0.5 ms
    against 1.2-1.9 per frame file; the same table and schema metadata)."""
    return pq.ParquetFile(source, pre_buffer=False).read(use_threads=False)


def _short(text: str) -> str:
    return text if len(text) <= 60 else text[:57] + "..."


class LabelStore:
    """Files of stage outputs under one root: a local directory or an object-store prefix."""

    def __init__(self, root: str | Path) -> None:
        self.root: StoragePath = as_path(root)

    def _stem(self, asset: str, scene: str | None, frame: str | None) -> StoragePath:
        """`<root>/<asset>/<scene>/<frame>` without extension; every part checked first, so that no
        partition key or scene name ('..', '/', '|', over-long) builds a path outside the store."""
        if not all(valid_scene_name(part) for part in asset.split("/")):
            raise LabelStoreError(f"asset {_short(asset)!r}: not a valid asset name for the label store ({SCENE_NAME_RULE})")
        for kind, part in (("scene", scene), ("frame", frame)):
            if part is not None and not valid_scene_name(part):
                raise LabelStoreError(f"asset {asset}: {kind} {_short(part)!r} cannot name a label-store file ({SCENE_NAME_RULE})")
        if scene is None:
            return self.root / asset / UNPARTITIONED
        return self.root / asset / scene / (frame if frame is not None else SCENE_LEVEL)

    def find(self, asset: str, scene: str | None = None, frame: str | None = None) -> StoragePath | None:
        """The stored file of a value, or None when it was never written."""
        found = existing_with_suffixes(self._stem(asset, scene, frame), _EXTENSIONS)
        return found[0] if found else None

    def write(self, asset: str, value: Any, scene: str | None = None, frame: str | None = None) -> StoragePath:
        """Store one value atomically, replacing any earlier one (of any type) at that place.

        A `FrameFailure` is stored as its JSON record; `read` gives it back as a FrameFailure.
        """
        stem = self._stem(asset, scene, frame)
        if isinstance(value, FrameFailure):
            value = value.to_stored()
        if isinstance(value, pa.Table):
            path, writer = stem.with_suffix(".parquet"), lambda tmp: pq.write_table(value, tmp)
        elif isinstance(value, (dict, list)):
            path, writer = stem.with_suffix(".json"), lambda tmp: _write_json(value, tmp)
        elif isinstance(value, np.ndarray):
            path, writer = stem.with_suffix(".npy"), lambda tmp: _write_npy(value, tmp)
        elif isinstance(value, (bytes, bytearray)):
            path, writer = stem.with_suffix(".bin"), lambda tmp: tmp.write_bytes(bytes(value))
        else:
            raise LabelStoreError(f"asset {asset}: cannot store a {type(value).__name__} (use an Arrow table, dict, list, ndarray or bytes)")
        atomic_write(path, writer)
        for other in existing_with_suffixes(stem, tuple(e for e in _EXTENSIONS if e != path.suffix)):
            other.unlink()
        return path

    def read(self, asset: str, scene: str | None = None, frame: str | None = None) -> Any:
        """Load one stored value.

        Raises:
            LabelStoreError: nothing is stored there, or the file cannot be read.
        """
        path = self.find(asset, scene, frame)
        where = f"asset {asset}" + (f", scene {scene}" if scene else "") + (f", frame {frame}" if frame else "")
        if path is None:
            raise LabelStoreError(f"{where}: nothing stored under {self._stem(asset, scene, frame)}.*; materialize it first")
        try:
            if path.suffix == ".parquet":
                return read_parquet(path)
            with open_for_reading(path) as f:
                if path.suffix == ".json":
                    value = json.loads(f.read())
                    return FrameFailure.from_stored(value) or value
                if path.suffix == ".npy":
                    return np.load(f, allow_pickle=False)
                return f.read()
        except (OSError, ValueError, pa.ArrowException) as exc:
            raise LabelStoreError(f"{where}: cannot read {path} ({type(exc).__name__}: {exc})") from exc

    def frames(self, asset: str, scene: str) -> list[str]:
        """Frame keys stored for one asset and scene, sorted."""
        entries = list_dir(self.root / asset / scene)
        keys = {e.path.stem for e in entries if not e.is_dir and e.path.suffix in _EXTENSIONS and not e.path.name.startswith(".")}
        keys.discard(SCENE_LEVEL)
        return sorted(keys)

    def scenes(self, asset: str) -> list[str]:
        """Scenes with anything stored for an asset, sorted."""
        return sorted(e.path.name for e in list_dir(self.root / asset) if e.is_dir)

    def assets(self) -> list[str]:
        """Assets with anything stored (folders under the root that are not hidden or `_`-prefixed), sorted."""
        return sorted(e.path.name for e in list_dir(self.root) if e.is_dir and not e.path.name.startswith((".", "_")))

    def iter_frames(self, asset: str, scene: str) -> Iterator[tuple[str, Any]]:
        """(frame key, value) of every stored frame of a scene, in frame order."""
        for frame in self.frames(asset, scene):
            yield frame, self.read(asset, scene, frame)
