"""2D stage assets: open-vocabulary detections and box-prompted instance masks per camera.

Both run over all cameras of all requested frames in one run (FRAME_BACKFILL), with the
detector and segmenter resources loaded once per run. Library: cm3d_pipeline.labeling.
"""

import dagster as dg
import pyarrow as pa

from assets._frames import frames_by_scene
from assets.partitions import frame_asset
from cm3d_pipeline.errors import PartitionError
from cm3d_pipeline.labeling.detectors import camera_views, detect_keyframes
from cm3d_pipeline.labeling.overlay import counts, overlay_camera, overlay_markdown
from cm3d_pipeline.labeling.segmenters import segment_frame_detections
from resources.models import Detector2D, Segmenter
from resources.sensor_logs import SensorLogStore

ORACLE_NOTE = "ORACLE: boxes are projected ground truth (ablation / synthetic demo), not detector output"


def _frame_metadata(table: pa.Table, backend: str, blind: tuple[str, ...], oracle: bool, overlay: str | None) -> dict:
    c = counts(table)
    meta = {"boxes": c["boxes"], "boxes_per_class": dg.MetadataValue.json(c["per_class"]),
            "boxes_per_camera": dg.MetadataValue.json(c["per_camera"]), "backend": backend,
            "classes_not_detectable": dg.MetadataValue.json(list(blind)), "oracle": oracle}
    if oracle:
        meta["oracle_note"] = ORACLE_NOTE
    if overlay:
        meta["overlay"] = dg.MetadataValue.md(overlay)
    return meta


@frame_asset("labeling_2d")
def camera_detections(
    context: dg.AssetExecutionContext, sensor_logs: SensorLogStore, detector: Detector2D, scene_manifest: dict[str, dict]
) -> dict[str, pa.Table]:
    """2D boxes of every camera of each keyframe (DETECTION_SCHEMA), stored-image pixels."""
    model = detector.get()
    out: dict[str, pa.Table] = {}
    for scene, frames in frames_by_scene(context, scene_manifest).items():
        with sensor_logs.open(scene) as log:
            tables = detect_keyframes(log, [i for _, i in frames], model, batch_size=detector.batch_size)
            for key, index in frames:
                out[key] = tables[index]
                cam = overlay_camera(out[key])
                image = camera_views(log, index, [cam])[0].image if cam else None
                overlay = overlay_markdown(image, out[key], cam, with_masks=False, title=f"{model.name} boxes") if cam else None
                context.add_asset_metadata(_frame_metadata(out[key], model.name, model.blind_classes, model.is_oracle, overlay),
                                           partition_key=key)
    return out


@frame_asset("labeling_2d", camera_detections=dg.AssetIn())
def camera_masks(
    context: dg.AssetExecutionContext, sensor_logs: SensorLogStore, segmenter: Segmenter,
    scene_manifest: dict[str, dict], camera_detections: dict[str, pa.Table],
) -> dict[str, pa.Table]:
    """One eroded instance mask per 2D box (MASK_SCHEMA, run-length encoded at the image size)."""
    model = segmenter.get()
    out: dict[str, pa.Table] = {}
    for scene, frames in frames_by_scene(context, scene_manifest).items():
        with sensor_logs.open(scene) as log:
            for key, index in frames:
                if key not in camera_detections:
                    raise PartitionError(key, "camera_detections is not materialized for this frame; materialize it first")
                table, images = segment_frame_detections(log, index, camera_detections[key], model,
                                                         erosion_iterations=segmenter.erosion_iterations,
                                                         erosion_kernel_px=segmenter.erosion_kernel_px)
                out[key] = table
                cam = overlay_camera(table)
                overlay = overlay_markdown(images[cam][0], table, cam, with_masks=True, title=f"{model.name} masks") if cam else None
                sources = sorted(set(table.column("source").to_pylist()))
                meta = _frame_metadata(table, model.name, (), "oracle" in sources, overlay)
                meta.update({"detector": ", ".join(sources), "mask_pixels": int(sum(table.column("mask_area").to_pylist()))})
                del meta["classes_not_detectable"]
                context.add_asset_metadata(meta, partition_key=key)
    return out
