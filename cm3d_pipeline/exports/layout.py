"""Where a scene's exports go inside an export folder (flat, one prefix per scene)."""

from __future__ import annotations

from pathlib import Path

from cm3d_pipeline.storage import as_path

FOXGLOVE_SUFFIX = "_pseudo_labels.mcap"
RESULTS_SUFFIX = "_results.json"
AGNOSTIC_RESULTS_SUFFIX = "_results_class_agnostic.json"
GT_SUFFIX = "_gt.json"


def foxglove_path(out_dir: str | Path, scene: str) -> Path:
    """`<out_dir>/<scene>_pseudo_labels.mcap`: the log plus its pseudo-labels, for Foxglove.

    Not `<scene>.mcap`, so that an export folder never looks like a log folder to discovery.
    """
    return as_path(out_dir) / f"{scene}{FOXGLOVE_SUFFIX}"


def results_path(out_dir: str | Path, scene: str, *, class_agnostic: bool = False) -> Path:
    """`<out_dir>/<scene>_results.json`: the pseudo-labels in nuScenes results JSON; with
    `class_agnostic`, `<scene>_results_class_agnostic.json`: every box of class "object"."""
    return as_path(out_dir) / f"{scene}{AGNOSTIC_RESULTS_SUFFIX if class_agnostic else RESULTS_SUFFIX}"


def gt_path(out_dir: str | Path, scene: str) -> Path:
    """`<out_dir>/<scene>_gt.json`: the scene's ground truth in the `cm3d eval --gt` format."""
    return as_path(out_dir) / f"{scene}{GT_SUFFIX}"
