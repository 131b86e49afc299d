"""Helpers shared by per-frame assets: which requested frames exist, and their keys."""

from collections import defaultdict

import dagster as dg
import pyarrow as pa

from cm3d_pipeline.boxes import empty_boxes
from cm3d_pipeline.errors import PartitionError
from cm3d_pipeline.scenes import frame_index
from resources.label_store import split_partition_key

def frames_by_scene(context: dg.AssetExecutionContext, manifests: dict[str, dict]) -> dict[str, list[tuple[str, int]]]:
    """Requested partitions grouped by scene as (partition key, keyframe index), existing frames only.

    Args:
        manifests: scene_manifest values keyed by scene.

    Raises:
        PartitionError: a single requested partition names a frame its scene does not have, or
            a scene has no manifest.
    """
    keys = list(context.partition_keys)
    grouped: dict[str, list[tuple[str, int]]] = defaultdict(list)
    skipped = []
    for key in keys:
        scene, frame = split_partition_key(key)
        if scene not in manifests:
            raise PartitionError(key, f"scene {scene} has no scene_manifest; materialize scene_manifest first")
        index = frame_index(frame or "")
        if index >= manifests[scene]["num_keyframes"]:
            skipped.append(key)
            continue
        grouped[scene].append((str(key), index))
    if skipped and len(keys) == 1:
        scene, _ = split_partition_key(keys[0])
        raise PartitionError(keys[0], f"scene {scene} has only {manifests[scene]['num_keyframes']} keyframes")
    if skipped:
        context.log.warning(f"skipping {len(skipped)} partitions that name frames their scene does not have: {skipped[:5]}")
    return dict(grouped)

def check_all_frames(asset: str, scene: str, manifest: dict, values: dict[str, object]) -> None:
    """Raise when a scene-level fan-in misses any of the scene's frames."""
    have = {split_partition_key(k)[1] for k in values}
    missing = [f for f in manifest["frames"] if f not in have]
    if missing:
        raise PartitionError(scene, f"{asset} is not materialized for frames {missing[:10]}{' ...' if len(missing) > 10 else ''}")


def scene_boxes(asset: str, scene: str, manifest: dict, values: dict[str, pa.Table]) -> pa.Table:
    """One scene's per-frame box tables (a fan-in dict of many scenes) concatenated in frame order.

    Raises:
        PartitionError: a frame the scene has is missing (check_all_frames).
    """
    mine = {k: t for k, t in values.items() if split_partition_key(k)[0] == scene}
    check_all_frames(asset, scene, manifest, mine)
    tables = [mine[k] for k in sorted(mine)]
    return pa.concat_tables(tables) if tables else empty_boxes()
