"""Offline 2D detectors on real data: quality of the final pseudo-labels against 2D time per keyframe.

Per detector setting: detection on every camera of every keyframe, GrabCut masks (the default,
80 px), then the default 3D stages and the scene step (study_label_quality.label_scene), scored
with the project's evaluator (nuScenes mAP / NDS / mATE / mAOE, class-agnostic AP). `s_per_kf`
is the 2D stage (detection + segmentation) per keyframe of 6 cameras 1600x900 on this machine's
cores, `det_s_per_kf` the detector alone. Data: the real scene-0061 keyframe and the whole
scene-0523 (40 keyframes), both from ../shared/data.

    python bench/bench_offline_2d.py [--data scene0061,scene0523] [--settings "coco-ssd 2x1 tiles;yolov4-tiny 832x480"]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import write_results  # noqa: E402
from bench.study_label_quality import score  # noqa: E402
from cm3d_pipeline.labeling.config import LabelingConfig  # noqa: E402
from cm3d_pipeline.labeling.detectors import detect_keyframes  # noqa: E402
from cm3d_pipeline.labeling.segmenters import segment_frame_detections  # noqa: E402
from cm3d_pipeline.sensors.reader import SceneLog  # noqa: E402
from resources.models import Detector2D, Segmenter  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
SETTINGS = {
    "coco-ssd full image": {"backend": "coco-ssd", "coco_tiles_x": 1},
    "coco-ssd 2x1 tiles": {"backend": "coco-ssd"},
    "yolov4-tiny 832x480": {"backend": "yolov4-tiny"},
    "yolov4-tiny 1024x576": {"backend": "yolov4-tiny", "yolo_input_width": 1024, "yolo_input_height": 576},
    "yolov4-tiny 1280x736": {"backend": "yolov4-tiny", "yolo_input_width": 1280, "yolo_input_height": 736},
    "coco-ssd 2x1 + yolov4-tiny 832x480": {"backend": "coco-ssd+yolov4-tiny"},
}


def import_data(name: str, out: Path) -> Path:
    """The cm3d log of one of the real data sets."""
    if name == "scene0061":
        from cm3d_pipeline.importers.nusc_sample import import_nusc_sample

        return Path(import_nusc_sample(SHARED / "nuscenes-scene0061-kf0", out)[0].path)
    from cm3d_pipeline.importers.nuscenes import import_nuscenes

    return Path(import_nuscenes(SHARED / "nuscenes-scene0523", out, version="v1.0-mini-extract")[0].path)


def label_2d(log_path: Path, detector: object, segmenter: object) -> tuple[dict, float, float]:
    """camera masks of every keyframe, and the seconds per keyframe of detection and of the whole 2D stage."""
    with SceneLog(log_path) as log:
        frames = list(range(log.num_keyframes))
        start = time.perf_counter()
        detections = detect_keyframes(log, frames, detector, batch_size=6)
        detected = time.perf_counter()
        masks = {(log.scene, i): segment_frame_detections(log, i, d, segmenter)[0] for i, d in detections.items()}
        done = time.perf_counter()
    return masks, (detected - start) / len(frames), (done - start) / len(frames)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="scene0061,scene0523")
    ap.add_argument("--settings", default="", help="semicolon-separated setting names (default: all)")
    ap.add_argument("--out", default="offline_2d", help="results name under bench/results (default offline_2d)")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="cm3d_offline_2d_"))
    segmenter = Segmenter().build()
    wanted = [s.strip() for s in args.settings.split(";") if s.strip()] or list(SETTINGS)
    rows: dict[str, dict] = {}
    for data in [d.strip() for d in args.data.split(",") if d.strip()]:
        log_path = import_data(data, tmp / data)
        for name in wanted:
            detector = Detector2D(**SETTINGS[name]).build()
            masks, det_s, total_s = label_2d(log_path, detector, segmenter)
            quality = score([log_path], masks, LabelingConfig())
            row = {"det_s_per_kf": round(det_s, 2), "s_per_kf": round(total_s, 2),
                   "detections_per_kf": round(sum(m.num_rows for m in masks.values()) / len(masks), 1),
                   **{k: quality[k] for k in ("mAP", "NDS", "mATE", "mAOE", "mAVE", "agnostic_AP")}}
            rows.setdefault(data, {})[name] = row
            print(f"{data} {name:24s} 2D {total_s:5.2f} s/kf (detector {det_s:4.2f})  mAP {row['mAP']:.3f}  NDS {row['NDS']:.3f}  "
                  f"class-agnostic {row['agnostic_AP']:.3f}  ({row['detections_per_kf']} boxes/kf)", flush=True)
    write_results(args.out, {"cores": os.cpu_count(), "segmenter": "grabcut 80 px", "labeling": "LabelingConfig() defaults",
                                 "rows": rows})


if __name__ == "__main__":
    main()
