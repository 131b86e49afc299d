"""Scene-level assets: the manifest of each registered sensor log."""

import dagster as dg

from assets.partitions import SCENES
from assets.provenance import versioned_output
from assets.retries import io_asset
from cm3d_pipeline.scenes import build_manifest
from cm3d_pipeline.storage import file_version
from resources.sensor_logs import SensorLogStore

LOG_VERSIONS = "log_versions"

@io_asset(
    partitions_def=SCENES,
    code_version="2",
    group_name="scenes",
    backfill_policy=dg.BackfillPolicy.single_run(),
    kinds={"mcap"},
)
def scene_manifest(context: dg.AssetExecutionContext, sensor_logs: SensorLogStore) -> dg.Output:
    """What each scene's log holds: keyframes, cameras, time span, map, ground truth.

    Its data version is its content's digest (without the log's path), so a changed log marks the
    scene's frames stale.
    """
    out, versions = {}, {}
    for scene in context.partition_keys:
        versions[scene] = file_version(sensor_logs.path(scene))  # before reading: a later change re-ingests
        with sensor_logs.open(scene) as log:
            out[scene] = build_manifest(log)
    # The frames sensor reads keyframes_per_scene to launch one run over each scene's frames.
    metadata: dict[str, object] = {
        "scenes": len(out),
        "keyframes_per_scene": dg.MetadataValue.json({s: m["num_keyframes"] for s, m in out.items()}),
        # the log file versions read: scene_log_sensor does not ingest a log again at its version
        LOG_VERSIONS: dg.MetadataValue.json(versions),
    }
    if len(out) == 1:
        m = next(iter(out.values()))
        metadata.update({
            "keyframes": m["num_keyframes"], "sweeps": m["num_sweeps"], "cameras": len(m["cameras"]),
            "duration_s": round(m["duration_s"], 2), "dataset": m["dataset"],
            "has_annotations": m["has_annotations"], "lanes": m["num_lanes"],
            "lidar_only_keyframes": sum(n == 0 for n in m["images_per_keyframe"]),
        })
    context.add_output_metadata(metadata)
    # the version ignores where the log lies: moving the data root re-labels nothing
    return versioned_output(context, out, {}, content={k: {f: v for f, v in m.items() if f != "path"} for k, m in out.items()})
