"""Asset checks on every per-frame labeling asset, and a per-scene pseudo-label quality floor.

Each check reads the run's partitions from the label store and applies the plain checks of
cm3d_pipeline.labeling.checks (finite values, boxes within the sensor range and near the ground,
sizes within a factor of the class priors, valid classes, 2D boxes and masks inside the image,
NMS output a subset of its input). Box assets have two checks: `<asset>_valid` (corruption:
non-finite values, non-positive sizes, unknown classes; blocking on the labels that feed
training, ground truth and fused_pseudo_labels, so a failure stops what depends on them) and
`<asset>_plausible` (range, ground, size priors; a warning: one odd pseudo-label should not stop
a scene). A failing check's description names the frame and the box. An asset's checks run as
one step (a multi-asset check, `<asset>_checks`) that reads each partition once: each check
still has its own name, severity and blocking, and can be selected alone.

The per-frame checks are unpartitioned: one result per run, over every frame the run labelled
(a scene's frames run), with the failing frames and their boxes in its metadata
(`failed_frames`). Dagster 1.13 resolves a partitioned check only in a single-partition run (an
`AssetCheckResult` has no partition), so partitioned specs left one PLANNED execution per frame
that never resolved; one evaluation per frame would also cost an event per check per frame.
"""


import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import dagster as dg
import numpy as np

from assets.partitions import SCENES, frame_partition_key
from assets.timing import COMPUTE_KEY
from cm3d_pipeline.classes import AGNOSTIC_CLASS, CLASSES
from cm3d_pipeline.errors import Cm3dError
from cm3d_pipeline.failures import FrameFailure
from cm3d_pipeline.labeling import checks
from cm3d_pipeline.labeling.priors import load_shape_priors
from cm3d_pipeline.labelstore import LabelStore
from cm3d_pipeline.scenes import frame_index
from resources.label_store import LabelStoreRoot, split_partition_key
from resources.labeling import LabelingSettings
from resources.sensor_logs import SensorLogStore

MAX_RANGE_M = 150.0  # every importer's LiDAR range is below this (nuScenes 70-100 m, AV2 ~200 m labelled to 150 m)
MAX_GRADE = 0.05  # ground height may change by 5 % of the distance from the ego (hills; AV2's city frame)
SIZE_FACTOR = 3.0
MAX_LISTED_FRAMES = 200  # failing frames a result's metadata lists by key (a scene has ~40)
MAP_FLOOR_ENV = "CM3D_SCENE_MAP_FLOOR"
DEFAULT_MAP_FLOOR = 0.05


def map_floor() -> float:
    """The per-scene pseudo-label mAP floor: $CM3D_SCENE_MAP_FLOOR when set, read when the check runs."""
    text = os.environ.get(MAP_FLOOR_ENV, "").strip()
    try:
        return float(text) if text else DEFAULT_MAP_FLOOR
    except ValueError as exc:
        raise Cm3dError(f"${MAP_FLOOR_ENV}={text!r} is not a number") from exc


FrameCheck = Callable[[Any, dict[str, Any]], list[checks.Problem]]


def _ego_xyz(store: LabelStore, sensor_logs: SensorLogStore, scene: str, index: int, cache: dict) -> np.ndarray:
    """The ego position at a keyframe: the scene_manifest's keyframe ego translations (read once per
    scene), or the sweep pose from the log when the log recorded none."""
    if scene not in cache:
        cache[scene] = store.read("scene_manifest", scene)["keyframe_ego_translation"]
    xyz = cache[scene][index]
    if xyz is None:
        with sensor_logs.open(scene) as log:
            xyz = log.keyframe(index).sweep.T_global_from_ego[:3, 3]
    return np.asarray(xyz, dtype=np.float64)


@dataclass(frozen=True)
class FrameRule:
    """One check of a per-frame asset: its name suffix, its rule and how a failure counts."""

    name: str
    rule: FrameCheck
    description: str
    blocking: bool = False
    needs_ego: bool = False
    severity: dg.AssetCheckSeverity = dg.AssetCheckSeverity.ERROR


def _checked_frames(context: dg.AssetCheckExecutionContext, store: LabelStore, asset: str) -> list[str]:
    """The frames a run's checks cover: the run's partitions, or, for a run of the checks alone
    (which Dagster runs unpartitioned), every frame of the asset in the label store."""
    try:
        return [str(k) for k in context.partition_keys]
    except dg.DagsterInvariantViolationError:  # "a non-partitioned run"
        pass
    return [str(frame_partition_key(scene, frame_index(frame))) for scene in store.scenes(asset) for frame in store.frames(asset, scene)]


def _frame_checks(asset: str, rules: list[FrameRule]) -> dg.AssetChecksDefinition:
    """The checks of one per-frame asset as one step: each partition is read once for all its rules.

    Each rule is a check of its own in the UI (`<asset>_<name>`, its own severity and blocking);
    a selection of some of them runs only those.
    """
    specs = {f"{asset}_{r.name}": r for r in rules}

    @dg.multi_asset_check(
        name=f"{asset}_checks", can_subset=True,
        specs=[dg.AssetCheckSpec(name, asset=asset, blocking=r.blocking, description=r.description)
               for name, r in specs.items()])
    def check(context: dg.AssetCheckExecutionContext, sensor_logs: SensorLogStore, label_store: LabelStoreRoot,
              labeling: LabelingSettings):
        start = time.perf_counter()
        store: LabelStore = label_store.store
        priors = load_shape_priors(labeling.config().lift.shape_priors)  # the table the lifting stage used
        chosen = {k.name: specs[k.name] for k in context.selected_asset_check_keys}
        cache: dict = {}
        failed: dict[str, dict[str, str]] = {name: {} for name in chosen}
        checked = damaged = 0
        scenes: set[str] = set()
        for key in _checked_frames(context, store, asset):
            scene, frame = split_partition_key(key)
            scenes.add(scene)
            if store.find(asset, scene, frame) is None:
                continue  # a frame the scene does not have (ranges skip those)
            extra: dict[str, Any] = {"store": store, "scene": scene, "frame": frame, "priors": priors}
            if any(r.needs_ego for r in chosen.values()):
                extra["ego"] = _ego_xyz(store, sensor_logs, scene, frame_index(frame or ""), cache)
            value = store.read(asset, scene, frame)
            if isinstance(value, FrameFailure):  # failed alone: its partition's metadata says why
                damaged += 1
                continue
            checked += 1
            for name, r in chosen.items():
                problems = r.rule(value, extra)
                if problems:
                    failed[name][str(key)] = checks.describe(problems, asset=asset, scene=scene, frame=frame_index(frame or ""))
        compute_s = round(time.perf_counter() - start, 4)
        for name, r in chosen.items():
            bad = list(failed[name].values())
            yield dg.AssetCheckResult(
                check_name=name, asset_key=asset, passed=not bad, severity=r.severity,
                description="; ".join(bad[:3]) + (f"; and {len(bad) - 3} more frames" if len(bad) > 3 else "")
                if bad else f"{checked} frames valid",
                metadata={COMPUTE_KEY: compute_s, "frames_checked": checked, "frames_failed": len(bad), "frames_failed_alone": damaged,
                          "scenes": dg.MetadataValue.json(sorted(scenes)),
                          "failed_frames": dg.MetadataValue.json(dict(list(failed[name].items())[:MAX_LISTED_FRAMES]))})

    return check


def _corrupt_boxes(classes: tuple[str, ...] = CLASSES) -> FrameCheck:
    """Non-finite values, non-positive sizes, unknown classes (range and ground unbounded)."""
    def rule(value: Any, extra: dict[str, Any]) -> list[checks.Problem]:
        return checks.check_boxes(value, ego_xyz=np.zeros(3), max_range_m=np.inf, ground_z=0.0, ground_tolerance_m=np.inf,
                                  floating_tolerance_m=np.inf, priors=None, classes=classes)

    return rule


def _implausible_boxes(*, priors: bool, classes: tuple[str, ...] = CLASSES) -> FrameCheck:
    """Boxes beyond the sensor range, under or far above the ground, or far from the class's size prior
    (the configured `lift.shape_priors` table)."""
    corrupt = _corrupt_boxes(classes)

    def rule(value: Any, extra: dict[str, Any]) -> list[checks.Problem]:
        ego = extra["ego"]
        found = checks.check_boxes(value, ego_xyz=ego, max_range_m=MAX_RANGE_M, ground_z=float(ego[2]), max_grade=MAX_GRADE,
                                   priors=extra["priors"] if priors else None, size_factor=SIZE_FACTOR, classes=classes)
        already = {(p.row, p.field) for p in corrupt(value, extra)}
        return [p for p in found if (p.row, p.field) not in already]

    return rule


def _box_checks(asset: str, *, blocking: bool, priors: bool, classes: tuple[str, ...] = CLASSES, what: str) -> dg.AssetChecksDefinition:
    return _frame_checks(asset, [
        FrameRule("valid", _corrupt_boxes(classes), blocking=blocking,
                  description=f"{what}: finite, positive sizes, valid classes" + (" (blocking: training reads it)" if blocking else "")),
        FrameRule("plausible", _implausible_boxes(priors=priors, classes=classes), needs_ego=True, severity=dg.AssetCheckSeverity.WARN,
                  description=f"{what}: within {MAX_RANGE_M:g} m, near the ground" + (", sizes within 3x of the class priors" if priors else "")),
    ])


def _nms_subset(value: Any, extra: dict[str, Any]) -> list[checks.Problem]:
    return checks.check_subset(value, extra["store"].read("frame_cuboids", extra["scene"], extra["frame"]))


def _one_check(asset: str, rule: FrameCheck, description: str) -> dg.AssetChecksDefinition:
    return _frame_checks(asset, [FrameRule("valid", rule, description=description)])


FRAME_CHECKS = [
    _box_checks("ground_truth_boxes", blocking=True, priors=False, what="ground-truth boxes"),
    _one_check("camera_detections", lambda v, e: checks.check_detections(v),
               "finite 2D boxes inside their image, scores in [0, 1], valid classes"),
    _one_check("camera_masks", lambda v, e: checks.check_masks(v),
               "masks at their image's size (run lengths, areas), boxes inside the image, valid classes"),
    _one_check("lidar_sweeps", lambda v, e: checks.check_points(v), "(N, 5) finite points"),
    _box_checks("frame_cuboids", blocking=False, priors=True, what="lifted cuboids"),
    _one_check("nms_cuboids", _nms_subset, "every NMS output box is one of its frame_cuboids"),
    _box_checks("bev_boxes", blocking=False, priors=False, classes=(*CLASSES, AGNOSTIC_CLASS), what="LiDAR-only boxes"),
    # "object": the class-agnostic labels of keyframes without camera images
    _box_checks("fused_pseudo_labels", blocking=True, priors=True, classes=(*CLASSES, AGNOSTIC_CLASS),
                what="the pseudo-labels pre-training reads"),
]


@dg.asset_check(asset="pseudo_label_eval", partitions_def=SCENES, blocking=False,
                description=f"pseudo-label mAP of the scene is at least ${MAP_FLOOR_ENV} (default {DEFAULT_MAP_FLOOR}) where it has ground truth")
def pseudo_label_map_floor(context: dg.AssetCheckExecutionContext, label_store: LabelStoreRoot) -> dg.AssetCheckResult:
    """Warn (non-blocking) when a scene's pseudo-labels score below the floor."""
    store = label_store.store
    floor = map_floor()
    low, scores = [], {}
    for scene in context.partition_keys:
        if store.find("pseudo_label_eval", scene) is None:
            continue
        result = store.read("pseudo_label_eval", scene)
        if result.get("evaluated"):
            scores[scene] = float(result["mAP"])
            if scores[scene] < floor:
                low.append(f"{scene} mAP {scores[scene]:.3f}")
    return dg.AssetCheckResult(
        passed=not low, severity=dg.AssetCheckSeverity.WARN,
        description=(f"below the floor {floor}: " + ", ".join(low)) if low else f"{len(scores)} scenes at or above {floor}",
        metadata={"mAP": dg.MetadataValue.json(scores)})


ASSET_CHECKS = [*FRAME_CHECKS, pseudo_label_map_floor]
