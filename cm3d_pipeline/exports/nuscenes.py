"""A scene's pseudo-labels as nuScenes results JSON, and its ground truth in the `cm3d eval` format.

Both files list every keyframe of the scene as a sample (token from the manifest), with an
empty list where it has no boxes, so `cm3d eval --gt <scene>_gt.json --pred <scene>_results.json`
evaluates the scene. Conversion is `evaluation.results_json`: size [w, l, h], rotation the
scalar-first quaternion [cos(yaw/2), 0, 0, sin(yaw/2)]. Predicted NaN velocities (unknown) are
written as 0, as the evaluation of box tables does; ground-truth NaN velocities as null.

Boxes of the class-agnostic class "object" (the LiDAR-only labels of keyframes without camera
images) have no nuScenes detection class: the per-class file leaves them out (`num_left_out`),
and the class-agnostic file (`class_agnostic=True`, `<scene>_results_class_agnostic.json`) writes
every box as "object", for `cm3d eval --protocol class-agnostic`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa

from cm3d_pipeline.boxes import as_class_agnostic, classified
from cm3d_pipeline.classes import AGNOSTIC_CLASS, CLASS_INDEX, CLASSES
from cm3d_pipeline.evaluation.pseudo_labels import samples_from_manifest
from cm3d_pipeline.evaluation.results_json import finite_velocities
from cm3d_pipeline.evaluation.results_json import boxes_to_ground_truth, boxes_to_results, write_json_atomic
from cm3d_pipeline.exports import layout
from cm3d_pipeline.exports._boxes import check_boxes, with_scene
from cm3d_pipeline.exports.errors import ExportError


@dataclass(frozen=True)
class NuscenesExport:
    """The files written for one scene.

    Attributes:
        results_json: The pseudo-labels, nuScenes results JSON.
        gt_json: The ground truth in the `cm3d eval --gt` format; None when the scene has none.
        num_boxes: Boxes in `results_json`.
        num_samples: Samples (keyframes) in each file.
        num_left_out: class-agnostic boxes left out of a per-class file (`cm3d export` warns of them).
    """

    results_json: Path
    gt_json: Path | None
    num_boxes: int
    num_samples: int
    num_left_out: int = 0


def results_meta(manifest: Mapping[str, Any], *, class_agnostic: bool = False) -> dict[str, bool]:
    """The results file's `meta`: the modalities the pseudo-labels used (the devkit only copies it),
    and whether every box is class-agnostic."""
    use_camera = any(n > 0 for n in manifest.get("images_per_keyframe", [1]))
    return {"use_camera": use_camera, "use_lidar": True, "use_radar": False, "use_map": bool(manifest.get("has_map", False)),
            "use_external": False, "class_agnostic": class_agnostic}


def export_nuscenes(
    boxes: pa.Table, manifest: Mapping[str, Any], out_dir: str | Path, gt: pa.Table | None = None, *,
    class_agnostic: bool = False,
) -> NuscenesExport:
    """Write `<out_dir>/<scene>_results.json` (class-agnostic: `<scene>_results_class_agnostic.json`)
    and, with ground truth, `<out_dir>/<scene>_gt.json`.

    Files are written atomically (temporary file and rename) and replace earlier ones.

    Args:
        boxes: The scene's pseudo-labels, BOX_SCHEMA, global frame; `frame` is the keyframe index,
            `scene` the manifest's `scene` (file stem) or `name` (dataset scene name).
        manifest: The scene's `scene_manifest` value (keyframe tokens, times, ego positions).
        out_dir: The export folder (created).
        gt: The scene's ground-truth boxes (`scene_ground_truth`); ignored, and no GT file
            written, when None or when the manifest says the log has no annotations.
        class_agnostic: write every box as class "object" (see the module docstring).

    Returns:
        The paths written and the counts.

    Raises:
        ExportError: the boxes do not belong to the scene's keyframes, have non-finite geometry,
            or a class outside the 10 detection classes and "object".
        EvaluationInputError: a value cannot be written in the format (e.g. a NaN score).
    """
    scene = str(manifest["scene"])
    names = {scene, str(manifest.get("name", scene))}
    num_keyframes = int(manifest["num_keyframes"])
    check_boxes(boxes, names, num_keyframes, where=f"pseudo-labels of scene {scene}")
    _check_classes(boxes, where=f"pseudo-labels of scene {scene}")
    num_in = boxes.num_rows
    boxes = as_class_agnostic(boxes) if class_agnostic else classified(boxes)
    try:
        samples = samples_from_manifest(dict(manifest))
    except ValueError as exc:
        raise ExportError(f"scene {scene}", str(exc)) from exc
    pred = finite_velocities(with_scene(boxes, scene))
    results = layout.results_path(out_dir, scene, class_agnostic=class_agnostic)
    write_json_atomic(results, boxes_to_results(pred, samples, meta=results_meta(manifest, class_agnostic=class_agnostic)))
    gt_json = None
    if gt is not None and manifest.get("has_annotations", False):
        check_boxes(gt, names, num_keyframes, where=f"ground truth of scene {scene}")
        gt_json = layout.gt_path(out_dir, scene)
        write_json_atomic(gt_json, boxes_to_ground_truth(with_scene(gt, scene), samples))
    return NuscenesExport(results_json=results, gt_json=gt_json, num_boxes=boxes.num_rows, num_samples=len(samples),
                          num_left_out=num_in - boxes.num_rows)


def _check_classes(boxes: pa.Table, *, where: str) -> None:
    names = boxes.column("class").to_pylist()
    bad = [r for r, name in enumerate(names) if name not in CLASS_INDEX and name != AGNOSTIC_CLASS]
    if bad:
        raise ExportError(where, f"row {bad[0]} has class {names[bad[0]]!r}; nuScenes results hold only the 10 "
                                 f"detection classes ({', '.join(CLASSES)}) and, class-agnostic, {AGNOSTIC_CLASS!r}")
