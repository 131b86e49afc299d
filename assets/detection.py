"""2D stage assets: open-vocabulary detections and box-prompted instance masks per camera.

Both run over all cameras of all requested frames in one run (FRAME_BACKFILL), with the
detector and segmenter resources loaded once per run. Library: cm3d_pipeline.labeling.
Overlay PNGs go to the label store (`<labels>/_overlays/<asset>/<scene>/<frame>.png`, path in
each partition's metadata); only each scene's first frame embeds a small image in the event log.
"""

import dagster as dg
import numpy as np
import pyarrow as pa

from assets._frames import FrameInputs, FrameValues, add_frame_metadata, frames_by_scene
from assets.partitions import frame_asset
from assets.placement import GPU_OP_TAGS, GPU_POOL
from assets.provenance import stage_settings, versioned_output
from cm3d_pipeline.atomic import atomic_write
from cm3d_pipeline.errors import Cm3dError, PartitionError
from cm3d_pipeline.labeling.detectors import detect_keyframes
from cm3d_pipeline.labeling.overlay import counts, markdown_image, overlay_camera, overlay_image, png_bytes, thumbnail
from cm3d_pipeline.labeling.segmenters import segment_frame_detections
from cm3d_pipeline.scenes import frame_key
from resources.label_store import LabelStoreRoot
from resources.labeling import LabelingSettings
from resources.models import Detector2D, Segmenter
from resources.sensor_logs import SensorLogStore

ORACLE_NOTE = "ORACLE: boxes are projected ground truth (ablation / synthetic demo), not detector output"


def _frame_metadata(table: pa.Table) -> dict:
    """What a user reads per frame: its box counts (per class, per camera)."""
    c = counts(table)
    return {"boxes": c["boxes"], "boxes_per_class": dg.MetadataValue.json(c["per_class"]),
            "boxes_per_camera": dg.MetadataValue.json(c["per_camera"])}


def _run_metadata(backend: str, oracle: bool, blind: tuple[str, ...] | None = None) -> dict:
    """What is the same for every frame of a run (the model), recorded once as output metadata."""
    meta: dict = {"backend": backend, "oracle": oracle}
    if blind is not None:
        meta["classes_not_detectable"] = dg.MetadataValue.json(list(blind))
    if oracle:
        meta["oracle_note"] = ORACLE_NOTE
    return meta


def _overlay_metadata(label_store: LabelStoreRoot, asset: str, scene: str, index: int, image: np.ndarray | None,
                      table: pa.Table, camera: str | None, *, with_masks: bool, title: str) -> dict:
    """Write one frame's overlay PNG to the label store; its path, plus a thumbnail on a scene's first frame."""
    if image is None or camera is None:
        return {}
    drawn = overlay_image(image, table, camera, with_masks=with_masks)
    path = label_store.store.root / "_overlays" / asset / scene / f"{frame_key(index)}.png"
    atomic_write(path, lambda tmp: tmp.write_bytes(png_bytes(drawn)))
    meta: dict = {"overlay_path": dg.MetadataValue.path(str(path)), "overlay_camera": camera}
    if index == 0:
        meta["overlay"] = dg.MetadataValue.md(markdown_image(thumbnail(drawn), f"{title} ({camera})"))
    return meta


@frame_asset("labeling_2d", code_version="1", pool=GPU_POOL, op_tags=GPU_OP_TAGS)
def camera_detections(
    context: dg.AssetExecutionContext, sensor_logs: SensorLogStore, detector: Detector2D, label_store: LabelStoreRoot,
    labeling: LabelingSettings, scene_manifest: dict[str, dict],
) -> dg.Output:
    """2D boxes of every camera of each keyframe (DETECTION_SCHEMA), stored-image pixels; a prompted
    detector gets the synonym table or the class names, as the labeling setting `synonym_prompts` says."""
    model = detector.get(synonym_prompts=labeling.config().synonym_prompts)
    out = FrameValues(context, "camera_detections")
    for scene, frames in frames_by_scene(context, scene_manifest).items():
        with sensor_logs.open(scene) as log:
            damaged: dict[int, Cm3dError] = {}
            tables = detect_keyframes(log, [i for _, i in frames], model, batch_size=detector.batch_size, damaged=damaged)
            for key, index in frames:
                if index in damaged:
                    out.fail(key, damaged[index])
                    continue
                table = tables[index]
                cam = overlay_camera(table)
                image = log.decode_image(log.camera_image(index, cam)) if cam else None
                meta = _frame_metadata(table)
                meta.update(_overlay_metadata(label_store, "camera_detections", scene, index, image, table, cam,
                                              with_masks=False, title=f"{model.name} boxes"))
                add_frame_metadata(context, key, meta)
                out.values[key] = table
    context.add_output_metadata(_run_metadata(model.name, model.is_oracle, model.blind_classes))
    return versioned_output(context, out.result(), stage_settings("camera_detections", {"detector": detector, "labeling": labeling}))


@frame_asset("labeling_2d", code_version="2", pool=GPU_POOL, op_tags=GPU_OP_TAGS, camera_detections=dg.AssetIn())
def camera_masks(
    context: dg.AssetExecutionContext, sensor_logs: SensorLogStore, segmenter: Segmenter, label_store: LabelStoreRoot,
    scene_manifest: dict[str, dict], camera_detections: FrameInputs,
) -> dg.Output:
    """One instance mask per 2D box as the segmenter gives it (MASK_SCHEMA, run-length encoded at
    the image size); the lifting stage erodes it (LiftConfig.erode_masks), the one erosion."""
    model = segmenter.get()
    out = FrameValues(context, "camera_masks")
    sources: set[str] = set()
    for scene, frames in frames_by_scene(context, scene_manifest).items():
        with sensor_logs.open(scene) as log:
            for key, index in frames:
                if key not in camera_detections:
                    raise PartitionError(key, "camera_detections is not materialized for this frame; materialize it first")
                segmented = out.attempt(key, lambda: segment_frame_detections(log, index, camera_detections[key], model),
                                        camera_detections[key])
                if segmented is None:
                    continue
                table, images = segmented
                out.values[key] = table
                cam = overlay_camera(table)
                sources.update(table.column("source").to_pylist())
                meta = _frame_metadata(table)
                meta["mask_pixels"] = int(sum(table.column("mask_area").to_pylist()))
                image = images[cam][0] if cam else None
                if cam and image is None:  # a segmenter that needs no pixels: decode the one image drawn
                    image = log.decode_image(log.camera_image(index, cam))
                meta.update(_overlay_metadata(label_store, "camera_masks", scene, index, image,
                                              table, cam, with_masks=True, title=f"{model.name} masks"))
                add_frame_metadata(context, key, meta)
    context.add_output_metadata({**_run_metadata(model.name, "oracle" in sources), "detector": ", ".join(sorted(sources))})
    return versioned_output(context, out.result(), stage_settings("camera_masks", {"segmenter": segmenter}))
