"""Checks and reshaping of a scene's box tables shared by the exports."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pyarrow as pa

from cm3d_pipeline.boxes import BOX_SCHEMA, empty_boxes
from cm3d_pipeline.exports.errors import ExportError

_GEOMETRY = ("x", "y", "z", "length", "width", "height", "yaw")


def check_boxes(boxes: pa.Table, scene_names: set[str], num_keyframes: int, *, where: str) -> None:
    """Raise ExportError unless `boxes` has BOX_SCHEMA's columns, one scene, valid frames, finite geometry.

    Args:
        scene_names: Accepted values of the `scene` column (file stem and dataset scene name).
        num_keyframes: Frames must lie in [0, num_keyframes).
        where: Names the boxes' origin in the message.
    """
    missing = [name for name in BOX_SCHEMA.names if name not in boxes.column_names]
    if missing:
        raise ExportError(where, f"not a BOX_SCHEMA table: columns {missing} are missing")
    if boxes.num_rows == 0:
        return
    scenes = set(boxes.column("scene").to_pylist())
    if not scenes <= scene_names:
        raise ExportError(where, f"rows of scenes {sorted(scenes - scene_names)} do not belong to scene {sorted(scene_names)}")
    frames = np.asarray(boxes.column("frame").to_numpy(zero_copy_only=False))
    bad = np.flatnonzero((frames < 0) | (frames >= num_keyframes))
    if len(bad):
        raise ExportError(where, f"row {bad[0]} has frame {frames[bad[0]]}; the scene has {num_keyframes} keyframes")
    geometry = np.stack([np.asarray(boxes.column(c).to_numpy(zero_copy_only=False), dtype=np.float64) for c in _GEOMETRY], 1)
    bad = np.flatnonzero(~np.all(np.isfinite(geometry), axis=1))
    if len(bad):
        raise ExportError(where, f"row {bad[0]} has non-finite geometry {dict(zip(_GEOMETRY, geometry[bad[0]].tolist()))}")


def with_scene(boxes: pa.Table, scene: str) -> pa.Table:
    """`boxes` with every `scene` value set to `scene` (the partition key / file stem)."""
    column = pa.array([scene] * boxes.num_rows, type=pa.string())
    return boxes.set_column(boxes.schema.get_field_index("scene"), "scene", column)


def scene_boxes(asset: str, manifest: Mapping, frames: Mapping[str, pa.Table]) -> pa.Table:
    """One table of a scene's boxes, frame order, from per-frame tables keyed by frame key ("000").

    Raises:
        ExportError: a frame of the scene (manifest["frames"]) has no table.
    """
    missing = [f for f in manifest["frames"] if f not in frames]
    if missing:
        more = " ..." if len(missing) > 10 else ""
        raise ExportError(f"scene {manifest['scene']}", f"{asset} is not stored for frames {missing[:10]}{more}; materialize it first")
    tables = [frames[f].select(BOX_SCHEMA.names).cast(BOX_SCHEMA) for f in manifest["frames"]]
    return pa.concat_tables(tables) if tables else empty_boxes()

