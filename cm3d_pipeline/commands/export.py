"""`cm3d export`: write per-scene exports of stored pseudo-labels (docs/exports.md).

Reads boxes from the label store (`<labels>/<asset>/<scene>/<frame>.parquet`) and manifests
(`scene_manifest`), and writes into `--out`, printing each path:
- `--format foxglove`: `<scene>_pseudo_labels.mcap`, the scene's log (from `--logs`) plus the boxes;
- `--format nuscenes`: `<scene>_results.json` and, when the scene has ground truth,
  `<scene>_gt.json` (from the stored `scene_ground_truth`, else read from the log in `--logs`);
  with `--class-agnostic`, `<scene>_results_class_agnostic.json`: every box as class "object"
  (the LiDAR-only labels of camera-less keyframes included), for `cm3d eval --protocol class-agnostic`.
Errors are `Cm3dError`s naming the scene and file; `cm3d` turns them into exit code 2.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

from cm3d_pipeline.storage import as_path

if TYPE_CHECKING:
    import pyarrow as pa

    from cm3d_pipeline.labelstore import LabelStore

logger = logging.getLogger(__name__)

DEFAULT_ASSET = "fused_pseudo_labels"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the `cm3d export` options on `parser`."""
    parser.add_argument("--format", required=True, choices=("nuscenes", "foxglove"), dest="export_format",
                        help="nuscenes: results JSON (+ ground-truth JSON); foxglove: the log plus a /pseudo_labels topic")
    parser.add_argument("--labels", required=True, metavar="LABEL_ROOT", help="the label store's root: a folder or URL (s3://bucket/labels)")
    parser.add_argument("--logs", metavar="LOG_DIR",
                        help="folder of <scene>.mcap logs (needed for foxglove; for nuscenes, the ground-truth "
                             "source when scene_ground_truth is not stored)")
    parser.add_argument("--out", required=True, metavar="OUT_DIR", help="folder to write the exports into")
    parser.add_argument("--scenes", metavar="A,B", help="comma-separated scenes (default: every scene stored for --asset)")
    parser.add_argument("--asset", default=DEFAULT_ASSET, help=f"the per-frame box asset to export (default {DEFAULT_ASSET})")
    parser.add_argument("--class-agnostic", action="store_true",
                        help="nuscenes: write every box as class 'object' into <scene>_results_class_agnostic.json "
                             "(includes the LiDAR-only labels of keyframes without images; score with "
                             "cm3d eval --protocol class-agnostic)")


def run(args: argparse.Namespace, *, stream: TextIO | None = None) -> int:
    """Export every chosen scene; returns the exit code (0).

    Raises:
        Cm3dError: nothing stored, a frame or manifest missing, a bad log or box table.
    """
    from cm3d_pipeline.exports.errors import ExportError
    from cm3d_pipeline.labelstore import LabelStore

    out = stream if stream is not None else sys.stdout
    store = LabelStore(args.labels)
    scenes = [s.strip() for s in args.scenes.split(",") if s.strip()] if args.scenes else store.scenes(args.asset)
    if not scenes:
        raise ExportError(as_path(args.labels) / args.asset, "no scene has stored boxes; materialize the asset first")
    if args.export_format == "foxglove" and not args.logs:
        raise ExportError("cm3d export", "--format foxglove needs --logs LOG_DIR (the input sensor logs)")
    if args.export_format == "foxglove" and args.class_agnostic:
        raise ExportError("cm3d export", "--class-agnostic applies to --format nuscenes (Foxglove shows every box's class)")
    for scene in scenes:
        for path in _export_scene(store, scene, args):
            out.write(f"{path}\n")
    return 0


def _export_scene(store: LabelStore, scene: str, args: argparse.Namespace) -> list[Path]:
    import pyarrow as pa

    from cm3d_pipeline.exports import layout
    from cm3d_pipeline.exports._boxes import scene_boxes
    from cm3d_pipeline.exports.errors import ExportError
    from cm3d_pipeline.exports.foxglove import export_foxglove
    from cm3d_pipeline.exports.nuscenes import export_nuscenes
    from cm3d_pipeline.boxes import empty_boxes
    from cm3d_pipeline.failures import FrameFailure

    manifest = store.read("scene_manifest", scene)
    frames = dict(store.iter_frames(args.asset, scene))
    failed = {k: v for k, v in frames.items() if isinstance(v, FrameFailure)}
    if failed:
        logger.warning("scene %s: %d keyframes failed alone when labeled and have no boxes in the export (%s)", scene,
                       len(failed), "; ".join(f"{k}: {v.line}" for k, v in list(failed.items())[:3]))
        frames = {k: empty_boxes() if k in failed else v for k, v in frames.items()}
    wrong = sorted(k for k, v in frames.items() if not isinstance(v, pa.Table))
    if wrong:
        raise ExportError(f"scene {scene}", f"asset {args.asset} holds no box tables (frames {wrong[:5]})")
    boxes = scene_boxes(args.asset, manifest, frames)
    if args.export_format == "foxglove":
        log_path = as_path(args.logs) / f"{scene}.mcap"
        return [export_foxglove(log_path, boxes, layout.foxglove_path(args.out, scene))]
    written = export_nuscenes(boxes, manifest, args.out, gt=_ground_truth(store, scene, manifest, args.logs),
                              class_agnostic=args.class_agnostic)
    if written.num_left_out:
        logger.warning("scene %s: %d class-agnostic boxes (labels of keyframes without camera images) are not in %s; "
                       "add --class-agnostic to export every box for cm3d eval --protocol class-agnostic", scene,
                       written.num_left_out, written.results_json.name)
    return [written.results_json] + ([written.gt_json] if written.gt_json is not None else [])


def _ground_truth(store: LabelStore, scene: str, manifest: dict, log_dir: str | None) -> pa.Table | None:
    """The scene's stored scene_ground_truth, else its boxes read from the log, else None."""
    import pyarrow as pa

    from cm3d_pipeline.sensors.reader import SceneLog

    if not manifest.get("has_annotations", False):
        return None
    if store.find("scene_ground_truth", scene) is not None:
        return store.read("scene_ground_truth", scene)
    if not log_dir:
        logger.warning("scene %s: no scene_ground_truth stored and no --logs given; %s not written", scene,
                       f"{scene}_gt.json")
        return None
    with SceneLog(as_path(log_dir) / f"{scene}.mcap") as log:
        tables = [log.annotations(i) for i in range(log.num_keyframes)]
    return pa.concat_tables([t for t in tables if t is not None])
