"""Label-quality study of the 3D stages: cache the 2D masks once, then score 3D configurations fast.

The 2D stage (detector + segmenter) dominates the cost and does not depend on the 3D settings,
so it runs once per keyframe and its masks are cached (`--cache`). Each configuration then runs
the 3D stages of the DAG in-process (library calls of lidar_sweeps, frame_cuboids, nms_cuboids,
bev_boxes, fused_pseudo_labels, identity score calibration) and is scored with the project's
evaluator: nuScenes mAP / NDS / TP errors and the class-agnostic AP. `cm3d ablation` gives the
same rows through Dagster; this script is the quick loop behind it.

    python bench/study_label_quality.py --synthetic 2 --keyframes 6 --out label_quality_synthetic_oracle
    python bench/study_label_quality.py --nuscenes ../shared/data/nuscenes-scene0061-kf0 --grabcut-crop-px 256 \
        --oracle-noise 0 --oracle-miss-rate 0 --out label_quality_nuscenes_oracle
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute  # noqa: F401  (pa.compute)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import write_results  # noqa: E402
from cm3d_pipeline.boxes import empty_boxes  # noqa: E402
from cm3d_pipeline.evaluation.pseudo_labels import evaluate_box_tables, samples_from_manifest  # noqa: E402
from cm3d_pipeline.labeling.accumulate import keyframe_points  # noqa: E402
from cm3d_pipeline.labeling.bev import bev_boxes  # noqa: E402
from cm3d_pipeline.labeling.config import BEYOND_PAPER_STEPS, LabelingConfig, ablation_configs  # noqa: E402
from cm3d_pipeline.labeling.fusion import ScoreCalibration, fuse_boxes  # noqa: E402
from cm3d_pipeline.labeling.lanes import LaneIndex  # noqa: E402
from cm3d_pipeline.labeling.lifting import FrameGeometry, lift_frame  # noqa: E402
from cm3d_pipeline.labeling.nms3d import nms_3d  # noqa: E402
from cm3d_pipeline.labeling.priors import load_shape_priors  # noqa: E402
from cm3d_pipeline.labeling.tracks import refine_log_scene  # noqa: E402
from cm3d_pipeline.scenes import build_manifest  # noqa: E402
from cm3d_pipeline.sensors.reader import SceneLog  # noqa: E402


HEADING_CLASSES = ("car", "truck", "bus", "trailer", "construction_vehicle", "barrier")


def cached_masks(logs: list[Path], cache: Path, detector: str, grabcut_crop_px: int, oracle_noise: float,
                 oracle_miss_rate: float, segmenter: str = "grabcut", oracle_min_lidar_points: int = 5
                 ) -> dict[tuple[str, int], pa.Table]:
    """camera_masks of every keyframe, computed once (oracle or coco-ssd + GrabCut) and cached."""
    from resources.models import Detector2D, Segmenter

    key = f"{detector}_{segmenter}_{grabcut_crop_px}_{oracle_noise}_{oracle_miss_rate}_" + "_".join(p.stem for p in logs)
    key += f"_min{oracle_min_lidar_points}" if oracle_min_lidar_points != 5 else ""
    path = cache / f"masks_{zlib.crc32(key.encode())}.pkl"
    if path.exists():
        return pickle.loads(path.read_bytes())
    det = Detector2D(backend=detector, oracle_noise=oracle_noise, oracle_miss_rate=oracle_miss_rate,
                     oracle_min_lidar_points=oracle_min_lidar_points).build()
    seg = Segmenter(backend=segmenter, grabcut_crop_px=grabcut_crop_px).build()
    out = {}
    for p in logs:
        with SceneLog(p) as log:
            out.update(keyframe_masks(log, det, seg))
    cache.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(out))
    return out


def keyframe_masks(log: SceneLog, detector: object, segmenter: object) -> dict[tuple[str, int], pa.Table]:
    """camera_masks of every keyframe of one log: the 2D stage's library calls (detector and segmenter backends)."""
    from cm3d_pipeline.labeling.detectors import detect_keyframes
    from cm3d_pipeline.labeling.segmenters import segment_frame_detections

    dets = detect_keyframes(log, list(range(log.num_keyframes)), detector, batch_size=6)
    return {(log.scene, i): segment_frame_detections(log, i, d, segmenter)[0] for i, d in dets.items()}


def label_scene(log: SceneLog, masks: dict[tuple[str, int], pa.Table], config: LabelingConfig) -> list[pa.Table]:
    """fused_pseudo_labels of every keyframe of one log under one configuration."""
    priors = load_shape_priors(config.lift.shape_priors)
    lanes = LaneIndex.build(log.lanes, config.lift.lane_step_m)
    out = []
    for i in range(log.num_keyframes):
        frame = log.keyframe(i)
        geo = FrameGeometry.from_keyframe(frame)
        points = keyframe_points(log, i, config.sweeps)
        lifted = lift_frame(masks[(log.scene, i)], points, geo, lanes, priors, config.lift, ground=config.ground,
                            motion=config.motion).boxes
        nmsed = nms_3d(lifted, config.nms.thresholds_m2) if config.nms.enabled else lifted
        lidar = bev_boxes(points, geo.T_global_from_lidar, config.bev, scene=log.scene, frame=i, timestamp_ns=geo.timestamp_ns).boxes
        out.append(fuse_boxes(nmsed, lidar, ScoreCalibration(), config.fusion, priors).boxes)
    return refine_log_scene(log, out, config, priors, lanes).boxes


def matched_errors(pred: pa.Table, gt: pa.Table, max_distance_m: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Per box with a same-class GT centre within 2 m in BEV: |bottom - GT bottom| (m), and for
    vehicles and barriers |yaw - GT yaw| (rad; modulo pi for barriers, as nuScenes scores them)."""
    bottoms, headings = [], []
    for cls in set(pred.column("class").to_pylist()):
        a = pred.filter(pa.compute.equal(pred.column("class"), cls))
        b = gt.filter(pa.compute.equal(gt.column("class"), cls))
        if not b.num_rows:
            continue
        d = np.hypot(a.column("x").to_numpy()[:, None] - b.column("x").to_numpy()[None],
                     a.column("y").to_numpy()[:, None] - b.column("y").to_numpy()[None])
        j, ok = d.argmin(axis=1), d.min(axis=1) < max_distance_m
        bottom = a.column("z").to_numpy() - a.column("height").to_numpy() / 2
        gt_bottom = b.column("z").to_numpy() - b.column("height").to_numpy() / 2
        bottoms.append(np.abs(bottom - gt_bottom[j])[ok])
        if cls in HEADING_CLASSES:
            period = np.pi if cls == "barrier" else 2 * np.pi
            d_yaw = (a.column("yaw").to_numpy() - b.column("yaw").to_numpy()[j] + period / 2) % period - period / 2
            headings.append(np.abs(d_yaw)[ok])
    flat = lambda parts: np.concatenate(parts) if parts else np.zeros(0)  # noqa: E731
    return flat(bottoms), flat(headings)


def score(logs: list[Path], masks: dict, config: LabelingConfig) -> dict[str, float]:
    preds, gts, samples, bottoms, headings = [], [], [], [], []
    for p in logs:
        with SceneLog(p) as log:
            scene_preds = label_scene(log, masks, config)
            scene_gts = [log.annotations(i) for i in range(log.num_keyframes)]
            for pr, g in zip(scene_preds, scene_gts):
                if pr.num_rows:
                    b_err, h_err = matched_errors(pr, g)
                    bottoms.append(b_err)
                    headings.append(h_err)
            preds += scene_preds
            gts += scene_gts
            samples += samples_from_manifest(build_manifest(log))
    pred = pa.concat_tables([t for t in preds if t.num_rows] or [empty_boxes()], promote_options="default")
    gt = pa.concat_tables(gts, promote_options="default")
    rep = evaluate_box_tables(pred, gt, samples)
    agn = evaluate_box_tables(pred, gt, samples, protocol="class-agnostic")
    m = rep.metrics.to_dict()
    return {"mAP": round(m["mAP"], 4), "NDS": round(m["NDS"], 4),
            **{k: round(m[k], 3) for k in ("mATE", "mASE", "mAOE", "mAVE")}, "agnostic_AP": round(agn.metrics.mean_ap, 4),
            "bottom_error_m": _median(bottoms, 3), "heading_error_deg": _median(headings, 1, np.degrees), "boxes": pred.num_rows}


def _median(parts: list[np.ndarray], digits: int, scale=lambda v: v) -> float | None:
    values = np.concatenate(parts) if parts else np.zeros(0)
    return round(float(scale(np.median(values))), digits) if len(values) else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--synthetic", type=int, default=2, help="synthetic scenes (the demo's generator and seed)")
    ap.add_argument("--keyframes", type=int, default=6)
    ap.add_argument("--nuscenes", type=Path, default=None, help="a nusc-sample folder: study the real keyframe instead")
    ap.add_argument("--av2", type=Path, default=None, help="an AV2 log or split folder: study its annotated sweeps instead")
    ap.add_argument("--logs", type=Path, default=None,
                    help="a folder of imported cm3d logs (e.g. `cm3d import nuscenes` of scene-0523): study them instead")
    ap.add_argument("--detector", default="oracle", choices=("oracle", "coco-ssd", "yolov4-tiny", "coco-ssd+yolov4-tiny"))
    ap.add_argument("--segmenter", default="grabcut", choices=("grabcut", "box"))
    ap.add_argument("--grabcut-crop-px", type=int, default=128)
    ap.add_argument("--oracle-noise", type=float, default=0.05, help="oracle box noise (the ablation's 0.05; 0 = exact boxes)")
    ap.add_argument("--oracle-miss-rate", type=float, default=0.1)
    ap.add_argument("--oracle-min-lidar-points", type=int, default=5,
                    help="the oracle boxes objects with this many LiDAR points (5; `cm3d label`'s default is 1)")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/cm3d_study_cache"))
    ap.add_argument("--rows", default="", help="comma-separated row names (default: all)")
    ap.add_argument("--out", default="label_quality", help="results name under bench/results (default label_quality)")
    args = ap.parse_args()
    if args.logs:
        logs = sorted(args.logs.glob("*.mcap"))
    elif args.nuscenes:
        from cm3d_pipeline.importers.nusc_sample import import_nusc_sample

        logs = [Path(r.path) for r in import_nusc_sample(args.nuscenes, args.cache / "nusc", overwrite=True)]
    elif args.av2:
        from cm3d_pipeline.importers.av2 import import_av2

        logs = [Path(r.path) for r in import_av2(args.av2, args.cache / "av2", overwrite=True)]
    else:
        from cm3d_pipeline.synth import SynthConfig, generate_scenes

        folder = args.cache / f"synth_{args.synthetic}x{args.keyframes}"
        logs = sorted(folder.glob("*.mcap")) if folder.exists() else []
        if len(logs) != args.synthetic:
            logs = [Path(p) for p in generate_scenes(folder, args.synthetic, seed=0,
                                                     config=SynthConfig().with_overrides(num_keyframes=args.keyframes))]
    masks = cached_masks(logs, args.cache, args.detector, args.grabcut_crop_px, args.oracle_noise, args.oracle_miss_rate,
                         args.segmenter, args.oracle_min_lidar_points)
    rows = study_rows()
    wanted = [r for r in args.rows.split(",") if r] or list(rows)
    table = {}
    for name in wanted:
        t0 = time.perf_counter()
        table[name] = score(logs, masks, rows[name]) | {"seconds": round(time.perf_counter() - t0, 1)}
        print(name, json.dumps(table[name]), flush=True)
    write_results(args.out, {"logs": [p.name for p in logs], "detector": args.detector, "segmenter": args.segmenter,
                             "grabcut_crop_px": args.grabcut_crop_px, "rows": table})


def study_rows() -> dict[str, LabelingConfig]:
    """The ablation's cumulative rows, plus each switch beyond the paper alone on the paper's row
    ("paper+<switch>") and alone off in the defaults ("defaults-<switch>")."""
    rows = dict(ablation_configs())
    paper, full = rows["+late_fusion"], LabelingConfig()
    for name, switch in BEYOND_PAPER_STEPS:
        rows[f"paper{name}"] = paper.with_overrides(**{switch: True})
        rows[f"defaults-{name.lstrip('+')}"] = full.with_overrides(**{switch: False})
    return rows


if __name__ == "__main__":
    main()
