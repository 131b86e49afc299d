"""Per-scene exports: the log plus pseudo-labels for Foxglove, and nuScenes results / GT JSON."""

import dagster as dg

from assets._frames import scene_boxes, scene_failures
from assets.evaluation import PREDICTIONS
from assets.partitions import SCENE_OF_FRAME, SCENES
from assets.retries import io_asset
from cm3d_pipeline import paths
from cm3d_pipeline.exports.scene import export_scene
from cm3d_pipeline.storage import StoragePath
from resources.sensor_logs import SensorLogStore


class SceneExportConfig(dg.Config):
    """Where exports go: `export_dir` (a folder or URL), else $CM3D_EXPORTS, else `<data root>/exports` (resolved at run time)."""

    export_dir: str = ""

    def directory(self) -> StoragePath:
        return paths.export_dir(self.export_dir or None)


@io_asset(
    partitions_def=SCENES,
    ins={PREDICTIONS: dg.AssetIn(partition_mapping=SCENE_OF_FRAME), "scene_manifest": dg.AssetIn(),
         "scene_ground_truth": dg.AssetIn()},
    code_version="2",
    group_name="exports",
    backfill_policy=dg.BackfillPolicy.single_run(),
    kinds={"mcap", "json"},
)
def scene_export(
    context: dg.AssetExecutionContext, config: SceneExportConfig, sensor_logs: SensorLogStore,
    fused_pseudo_labels: dict, scene_manifest: dict, scene_ground_truth: dict,
) -> dict[str, dict]:
    """Each scene's Foxglove MCAP (log + /pseudo_labels) and nuScenes results JSON (+ GT JSON)."""
    out_dir = config.directory()
    out: dict[str, dict] = {}
    for scene, manifest in scene_manifest.items():
        boxes = scene_boxes(PREDICTIONS, scene, manifest, fused_pseudo_labels)
        written = export_scene(sensor_logs.path(scene), boxes, manifest, out_dir, gt=scene_ground_truth.get(scene))
        failed = {f: v.line for f, v in scene_failures(scene, fused_pseudo_labels).items()}
        out[scene] = {**written.to_dict(), **({"frames_failed_alone": failed} if failed else {})}
    metadata: dict[str, object] = {"scenes": len(out), "boxes": sum(v["boxes"] for v in out.values()),
                                   "frames_failed_alone": sum(len(v.get("frames_failed_alone", {})) for v in out.values()),
                                   "export_dir": dg.MetadataValue.path(str(out_dir))}
    if len(out) == 1:
        files = next(iter(out.values()))
        metadata.update({key: dg.MetadataValue.path(files[key]) for key in ("foxglove", "results_json", "agnostic_results_json", "gt_json") if files[key]})
    context.add_output_metadata(metadata)
    return out
