"""The label store: one file per (asset, scene, frame), written atomically.

Layout: `<root>/<asset>/<scene>/<frame>.<ext>` for per-frame values and
`<root>/<asset>/<scene>/scene.<ext>` for scene-level values, `<root>/<asset>/all.<ext>` for
unpartitioned ones. Arrow tables are Parquet, dicts and lists JSON, numpy arrays .npy, bytes
.bin. Model stages read labels here directly instead of through thousands of IO-manager loads.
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


class LabelStore:
    """Files of stage outputs under one root directory (local paths)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def _stem(self, asset: str, scene: str | None, frame: str | None) -> Path:
        if scene is None:
            return self.root / asset / UNPARTITIONED
        return self.root / asset / scene / (frame if frame is not None else SCENE_LEVEL)

    def find(self, asset: str, scene: str | None = None, frame: str | None = None) -> Path | None:
        """The stored file of a value, or None when it was never written."""
        stem = self._stem(asset, scene, frame)
        for ext in _EXTENSIONS:
            candidate = stem.with_suffix(ext)
            if candidate.exists():
                return candidate
        return None

    def write(self, asset: str, value: Any, scene: str | None = None, frame: str | None = None) -> Path:
        """Store one value atomically, replacing any earlier one (of any type) at that place."""
        stem = self._stem(asset, scene, frame)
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
        for ext in _EXTENSIONS:
            other = stem.with_suffix(ext)
            if other != path:
                other.unlink(missing_ok=True)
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
                return pq.read_table(path)
            if path.suffix == ".json":
                return json.loads(path.read_text())
            if path.suffix == ".npy":
                return np.load(path, allow_pickle=False)
            return path.read_bytes()
        except (OSError, ValueError, pa.ArrowException) as exc:
            raise LabelStoreError(f"{where}: cannot read {path} ({type(exc).__name__}: {exc})") from exc

    def frames(self, asset: str, scene: str) -> list[str]:
        """Frame keys stored for one asset and scene, sorted."""
        directory = self.root / asset / scene
        if not directory.is_dir():
            return []
        keys = {p.stem for p in directory.iterdir() if p.suffix in _EXTENSIONS and not p.name.startswith(".")}
        keys.discard(SCENE_LEVEL)
        return sorted(keys)

    def scenes(self, asset: str) -> list[str]:
        """Scenes with anything stored for an asset, sorted."""
        directory = self.root / asset
        if not directory.is_dir():
            return []
        return sorted(p.name for p in directory.iterdir() if p.is_dir())

    def iter_frames(self, asset: str, scene: str) -> Iterator[tuple[str, Any]]:
        """(frame key, value) of every stored frame of a scene, in frame order."""
        for frame in self.frames(asset, scene):
            yield frame, self.read(asset, scene, frame)
