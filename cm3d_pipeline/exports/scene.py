"""Both exports of one scene at once: the Foxglove MCAP and the nuScenes JSON files."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa

from cm3d_pipeline.exports import layout
from cm3d_pipeline.exports.foxglove import export_foxglove
from cm3d_pipeline.exports.nuscenes import export_nuscenes


@dataclass(frozen=True)
class SceneExport:
    """The files written for one scene.

    Attributes:
        scene: The scene (partition key, log file stem).
        foxglove: `<scene>_pseudo_labels.mcap`.
        results_json: `<scene>_results.json` (the boxes with a detection class).
        agnostic_results_json: `<scene>_results_class_agnostic.json` (every box, class "object").
        gt_json: `<scene>_gt.json`, or None when the scene has no ground truth.
        num_boxes: Pseudo-label boxes exported.
    """

    scene: str
    foxglove: Path
    results_json: Path
    agnostic_results_json: Path
    gt_json: Path | None
    num_boxes: int

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: paths as strings, `gt_json` None when absent."""
        return {"foxglove": str(self.foxglove), "results_json": str(self.results_json),
                "agnostic_results_json": str(self.agnostic_results_json),
                "gt_json": None if self.gt_json is None else str(self.gt_json), "boxes": self.num_boxes}


def export_scene(
    log_path: str | Path, boxes: pa.Table, manifest: Mapping[str, Any], out_dir: str | Path, gt: pa.Table | None = None
) -> SceneExport:
    """Write a scene's Foxglove MCAP and nuScenes JSON files (per-class and class-agnostic) into `out_dir`
    (see `cm3d_pipeline.exports.layout`).

    Args:
        log_path: The scene's sensor log.
        boxes: The scene's pseudo-labels (BOX_SCHEMA, global frame).
        manifest: The scene's `scene_manifest` value.
        out_dir: The export folder (created).
        gt: The scene's ground truth; no GT file when None or the log has no annotations.

    Raises:
        ExportError, SensorLogError, EvaluationInputError: as `export_foxglove` and `export_nuscenes`.
    """
    scene = str(manifest["scene"])
    nusc = export_nuscenes(boxes, manifest, out_dir, gt=gt)
    agnostic = export_nuscenes(boxes, manifest, out_dir, class_agnostic=True)
    fox = export_foxglove(log_path, boxes, layout.foxglove_path(out_dir, scene))
    return SceneExport(scene=scene, foxglove=fox, results_json=nusc.results_json, agnostic_results_json=agnostic.results_json,
                       gt_json=nusc.gt_json, num_boxes=boxes.num_rows)
