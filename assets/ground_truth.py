"""Ground-truth assets: per-frame boxes read from the logs, and their per-scene fan-in."""

from collections import Counter

import dagster as dg
import pyarrow as pa

from assets._frames import frames_by_scene, scene_boxes
from assets.partitions import SCENE_OF_FRAME, SCENES, frame_asset
from assets.provenance import versioned_output
from assets.retries import io_asset
from cm3d_pipeline.boxes import empty_boxes
from resources.sensor_logs import SensorLogStore

@frame_asset("ground_truth", code_version="1")
def ground_truth_boxes(
    context: dg.AssetExecutionContext, sensor_logs: SensorLogStore, scene_manifest: dict[str, dict]
) -> dg.Output:
    """Ground-truth boxes of each keyframe (global frame, BOX_SCHEMA); empty where a log has none."""
    out: dict[str, pa.Table] = {}
    for scene, frames in frames_by_scene(context, scene_manifest).items():
        with sensor_logs.open(scene) as log:
            for key, index in frames:
                table = log.annotations(index)  # the annotation topic alone: no points or images
                out[key] = table if table is not None else empty_boxes()
    counts = Counter(c for t in out.values() for c in t.column("class").to_pylist())
    context.add_output_metadata({
        "frames": len(out), "boxes": sum(t.num_rows for t in out.values()),
        "boxes_per_class": dg.MetadataValue.json(dict(sorted(counts.items()))),
    })
    return versioned_output(context, out, {})

@io_asset(
    partitions_def=SCENES,
    ins={
        "ground_truth_boxes": dg.AssetIn(partition_mapping=SCENE_OF_FRAME),
        "scene_manifest": dg.AssetIn(),
    },
    code_version="1",
    group_name="ground_truth",
    backfill_policy=dg.BackfillPolicy.single_run(),
)
def scene_ground_truth(
    context: dg.AssetExecutionContext, ground_truth_boxes: dict[str, pa.Table], scene_manifest: dict[str, dict]
) -> dict[str, pa.Table]:
    """All ground-truth boxes of each scene in one table, frame order (fan-in of the frames)."""
    out = {}
    for scene, manifest in scene_manifest.items():
        out[scene] = scene_boxes("ground_truth_boxes", scene, manifest, ground_truth_boxes)
    total = sum(t.num_rows for t in out.values())
    context.add_output_metadata({"scenes": len(out), "boxes": total})
    return out
