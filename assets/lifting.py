"""3D labeling assets: sweeps, frame cuboids, cross-camera NMS, LiDAR-only BEV boxes, late fusion.

Per-frame assets (FRAMES partitions; one run per scene covers its frames). Each loads its
inputs, calls one library function per frame, and attaches counts, heading sources and the
reasons for empty outputs as metadata. Parameters come from the one `labeling` resource
(resources.labeling.LabelingSettings: dotted overrides of LabelingConfig), so one run cannot mix
settings; each output records its settings digest and a data version (assets.provenance).
"""

from collections import Counter

import dagster as dg
import numpy as np
import pyarrow as pa

from assets._frames import FrameInputs, FrameValues, frames_by_scene
from assets.partitions import SCENE_FRAMES, frame_asset, frame_partition_key
from assets.provenance import stage_settings, versioned_output
from cm3d_pipeline.boxes import empty_boxes
from cm3d_pipeline.failures import FrameFailure
from cm3d_pipeline.labeling.accumulate import keyframe_points, sweeps_accumulated
from cm3d_pipeline.labeling.bev import bev_boxes as make_bev_boxes
from cm3d_pipeline.labeling.config import LabelingConfigError
from cm3d_pipeline.labeling.fusion import ScoreCalibration, fuse_boxes, lidar_only_labels, load_calibration
from cm3d_pipeline.labeling.lanes import LaneIndex
from cm3d_pipeline.labeling.lifting import FrameGeometry, lift_frame
from cm3d_pipeline.labeling.nms3d import nms_3d
from cm3d_pipeline.labeling.priors import load_shape_priors
from cm3d_pipeline.labeling.records import MASK_SCHEMA
from cm3d_pipeline.labeling.tracks import refine_log_scene
from resources.label_store import LabelStoreRoot
from resources.labeling import LabelingSettings
from resources.models import Segmenter
from resources.sensor_logs import SensorLogStore

GROUP = "labeling_3d"


@frame_asset(GROUP, code_version="1")
def lidar_sweeps(context: dg.AssetExecutionContext, labeling: LabelingSettings, sensor_logs: SensorLogStore,
                 scene_manifest: dict[str, dict]) -> dg.Output:
    """Accumulated sweeps per keyframe: (N, 5) float32 x, y, z (keyframe LiDAR frame), intensity, time lag s."""
    cfg = labeling.config().sweeps
    out = FrameValues(context, "lidar_sweeps")
    accumulated = 1
    for scene, frames in frames_by_scene(context, scene_manifest).items():
        with sensor_logs.open(scene) as log:
            for key, index in frames:
                points = out.attempt(key, lambda: keyframe_points(log, index, cfg))
                if points is not None:
                    out.values[key] = points
            accumulated = max(accumulated, sweeps_accumulated(log, cfg))
    values = out.result()
    sizes = [len(v) for v in values.values() if isinstance(v, np.ndarray)]
    context.add_output_metadata({"frames": len(values), "points_mean": float(np.mean(sizes)) if sizes else 0.0,
                                 "sweeps": accumulated, "direction": cfg.direction,
                                 "max_lag_s": cfg.max_lag_s, "frame": "keyframe LiDAR"})
    return versioned_output(context, values, stage_settings("lidar_sweeps", {"labeling": labeling}))


@frame_asset(GROUP, code_version="5", lidar_sweeps=dg.AssetIn(), camera_masks=dg.AssetIn(key="camera_masks"))
def frame_cuboids(context: dg.AssetExecutionContext, labeling: LabelingSettings, sensor_logs: SensorLogStore,
                  scene_manifest: dict[str, dict], lidar_sweeps: FrameInputs,
                  camera_masks: FrameInputs) -> dg.Output:
    """Masks lifted to cuboids per keyframe (BOX_SCHEMA, global frame), lane index built once per scene;
    local ground, per-object motion (vx, vy) and fitted headings as the labeling settings say."""
    cfg = labeling.config()
    priors = load_shape_priors(cfg.lift.shape_priors)
    frame_values = FrameValues(context, "frame_cuboids")
    reasons: Counter = Counter()
    sources: Counter = Counter()
    for scene, frames in frames_by_scene(context, scene_manifest).items():
        with sensor_logs.open(scene) as log:
            lanes = LaneIndex.build(log.lanes, cfg.lift.lane_step_m)
            for key, index in frames:
                masks = camera_masks.get(key, MASK_SCHEMA.empty_table())
                points = lidar_sweeps.get(key, np.zeros((0, 5), np.float32))
                result = frame_values.attempt(key, lambda: lift_frame(masks, points, FrameGeometry.from_log(log, index), lanes, priors,
                                                                      cfg.lift, ground=cfg.ground, motion=cfg.motion), masks, points)
                if result is None:
                    continue
                frame_values.values[key] = result.boxes
                reasons.update(result.reasons)
                sources.update(result.heading_sources)
    values = frame_values.result()
    out = {k: v for k, v in values.items() if isinstance(v, pa.Table)}
    context.add_output_metadata({
        "frames": len(out), "boxes": sum(t.num_rows for t in out.values()),
        "empty_frames": sum(t.num_rows == 0 for t in out.values()),
        "heading_sources": dg.MetadataValue.json(dict(sources)), "reasons": dg.MetadataValue.json(dict(reasons)),
        "moving_boxes": sum(int(np.count_nonzero(np.hypot(t.column("vx").to_numpy(), t.column("vy").to_numpy()) > 0)) for t in out.values()),
        "shape_priors": priors.name,
        "config": dg.MetadataValue.json({k: v for k, v in cfg.to_dict().items() if k in ("lift", "ground", "motion")}),
    })
    return versioned_output(context, values, stage_settings("frame_cuboids", {"labeling": labeling}))


@frame_asset(GROUP, code_version="3", with_manifest=False)
def nms_cuboids(context: dg.AssetExecutionContext, labeling: LabelingSettings, frame_cuboids: FrameInputs) -> dg.Output:
    """Frame cuboids after per-class circle NMS across cameras (pass-through when switched off)."""
    cfg = labeling.config().nms
    values = FrameValues(context, "nms_cuboids")
    for key, table in frame_cuboids.items():
        kept = values.attempt(key, lambda: nms_3d(table, cfg.thresholds_m2) if cfg.enabled else table, table)
        if kept is not None:
            values.values[key] = kept
    out = values.result()
    before, after = (sum(t.num_rows for t in tables.values() if isinstance(t, pa.Table)) for tables in (frame_cuboids, out))
    context.add_output_metadata({"frames": len(out), "boxes_in": before, "boxes_out": after, "enabled": cfg.enabled})
    return versioned_output(context, out, stage_settings("nms_cuboids", {"labeling": labeling}))


@frame_asset(GROUP, code_version="1", lidar_sweeps=dg.AssetIn())
def bev_boxes(context: dg.AssetExecutionContext, labeling: LabelingSettings, sensor_logs: SensorLogStore, segmenter: Segmenter,
              scene_manifest: dict[str, dict], lidar_sweeps: FrameInputs) -> dg.Output:
    """Class-agnostic LiDAR-only boxes per keyframe (BOX_SCHEMA, global frame, class "object").

    `bev.backend: sam` (SAM3D) prompts the run's `segmenter` resource, which must then be the
    "sam" backend (its model loads once per run); "components" (the offline default) uses no model.
    """
    cfg = labeling.config().bev
    model = None
    if cfg.backend == "sam":
        if segmenter.backend != "sam":
            raise LabelingConfigError("bev.backend", cfg.backend, f"needs the segmenter resource's backend 'sam', not "
                                      f"{segmenter.backend!r} (set segmenter backend/weights, or bev.backend 'components')")
        model = segmenter.get()
    values = FrameValues(context, "bev_boxes")
    reasons: Counter = Counter()
    backend = ""
    for scene, frames in frames_by_scene(context, scene_manifest).items():
        with sensor_logs.open(scene) as log:
            for key, index in frames:
                points = lidar_sweeps.get(key, np.zeros((0, 5), np.float32))
                result = values.attempt(key, lambda: _bev_frame(log, index, points, cfg, model), points)
                if result is None:
                    continue
                values.values[key], backend = result.boxes, result.backend
                reasons.update([result.reason] if result.reason else [])
    out = values.result()
    context.add_output_metadata({"frames": len(out), "boxes": sum(t.num_rows for t in out.values() if isinstance(t, pa.Table)),
                                 "backend": backend or cfg.backend, "reasons": dg.MetadataValue.json(dict(reasons))})
    return versioned_output(context, out, stage_settings("bev_boxes", {"labeling": labeling, "segmenter": segmenter}))


@frame_asset(GROUP, code_version="7", deps=["fusion_calibration"],
             nms_cuboids=dg.AssetIn(partition_mapping=SCENE_FRAMES), bev_boxes=dg.AssetIn(partition_mapping=SCENE_FRAMES))
def fused_pseudo_labels(context: dg.AssetExecutionContext, labeling: LabelingSettings, label_store: LabelStoreRoot,
                        sensor_logs: SensorLogStore, scene_manifest: dict[str, dict], nms_cuboids: FrameInputs,
                        bev_boxes: FrameInputs) -> dg.Output:
    """The final pseudo-labels: NMS cuboids late-fused with the LiDAR-only boxes (BOX_SCHEMA, global),
    then refined over the whole scene (tracks, one box per static object, persistence).

    A keyframe without camera images gets its LiDAR-only boxes instead, class "object"
    (`fusion.label_lidar_only_frames`). The LiDAR-only scores are calibrated by the
    `fusion_calibration` asset when it is materialized (and `fusion.use_calibration` is on),
    else left as they are: a refit marks this stage stale. Unmatched LiDAR-only boxes are kept
    as proposals classed by shape (`fusion.keep_unmatched_lidar`). The last step uses every
    keyframe of the scene (its inputs are all frames of each requested frame's scene, so a change
    in one keyframe marks the scene's labels stale): `tracks.*`, labeling/tracks.py.
    """
    config = labeling.config()
    cfg = config.fusion
    artifact = label_store.store.find("fusion_calibration") if cfg.use_calibration else None
    calibration = load_calibration(artifact) if artifact is not None else ScoreCalibration()
    priors = load_shape_priors(config.lift.shape_priors)
    out = FrameValues(context, "fused_pseudo_labels")
    stats: Counter = Counter()
    for scene, frames in frames_by_scene(context, scene_manifest).items():
        manifest = scene_manifest[scene]
        keys = [str(frame_partition_key(scene, i)) for i in range(manifest["num_keyframes"])]
        lidar_only = _lidar_only_frames(manifest) if cfg.label_lidar_only_frames else set()
        # the scene step needs every keyframe fused; without it only the requested ones are
        wanted = set(range(len(keys))) if config.tracks.enabled else {index for _, index in frames}
        fused, failed = [], {}
        for index, key in enumerate(keys):
            upstream = next((v for v in (nms_cuboids.get(key), bev_boxes.get(key)) if isinstance(v, FrameFailure)), None)
            if upstream is not None:  # failed alone upstream: no labels, no points in the scene step
                failed[index] = upstream
                fused.append(empty_boxes())
                continue
            if index not in wanted:
                fused.append(empty_boxes())
                continue
            if key not in nms_cuboids:
                stats["frames_without_cuboids"] += 1
                fused.append(empty_boxes())
                continue
            lidar = bev_boxes.get(key, empty_boxes())
            result = (lidar_only_labels(lidar, calibration) if index in lidar_only
                      else fuse_boxes(nms_cuboids[key], lidar, calibration, cfg, priors))
            fused.append(result.boxes)
            stats.update(result.stats)
        if config.tracks.enabled:
            with sensor_logs.open(scene) as log:
                refined = refine_log_scene(log, fused, config, priors, LaneIndex.build(log.lanes, config.lift.lane_step_m),
                                           damaged=set(failed))
            fused = refined.boxes
            stats.update({f"tracks.{k}": v for k, v in refined.stats.items()})
        for key, index in frames:
            if index in failed:
                out.fail(key, failed[index])
            else:
                out.values[key] = fused[index]
    values = out.result()
    tables = [t for t in values.values() if isinstance(t, pa.Table)]
    context.add_output_metadata({"frames": len(values), "boxes": sum(t.num_rows for t in tables),
                                 "fusion": dg.MetadataValue.json(dict(stats)), "enabled": cfg.enabled,
                                 "tracks": config.tracks.enabled,
                                 "calibration": dg.MetadataValue.json(calibration.to_dict())})
    return versioned_output(context, values, stage_settings("fused_pseudo_labels", {"labeling": labeling}))


def _bev_frame(log: object, index: int, points: np.ndarray, cfg: object, model: object) -> object:
    """bev_boxes' result for one keyframe (its geometry read from the log)."""
    geo = FrameGeometry.from_log(log, index)
    return make_bev_boxes(points, geo.T_global_from_lidar, cfg, segmenter=model, scene=log.scene, frame=index,
                          timestamp_ns=geo.timestamp_ns)


def _lidar_only_frames(manifest: dict) -> set[int]:
    """Keyframes whose manifest says they have no camera image (`images_per_keyframe` 0)."""
    images = manifest.get("images_per_keyframe")
    return {i for i, n in enumerate(images or []) if n == 0}


LIFTING_ASSETS = [lidar_sweeps, frame_cuboids, nms_cuboids, bev_boxes, fused_pseudo_labels]
