"""Benchmark of the 2D stage: per-image detector time and per-box segmenter time, CPU (and GPU).

Runs on the real nuScenes keyframe in ../shared/data (6 images, 1600x900). Backends that need
weights (grounding-dino, owlv2, sam) are timed only when their directories are given.

    python bench/bench_2d.py [--grounding-dino DIR] [--owlv2 DIR] [--sam DIR] [--repeats 3]

Writes bench/results/labeling_2d.json.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path


sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import best_of, write_results  # noqa: E402
from cm3d_pipeline.importers.nusc_sample import import_nusc_sample  # noqa: E402
from cm3d_pipeline.labeling.detectors import camera_views  # noqa: E402
from cm3d_pipeline.sensors import SceneLog  # noqa: E402
from resources.models import Detector2D, Segmenter  # noqa: E402

SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "data" / "nuscenes-scene0061-kf0"


def _devices() -> list[str]:
    import torch

    return ["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"]


def time_detectors(views: list, args: argparse.Namespace) -> dict:
    configs = {
        "coco-ssd (full image + 2x1 tiles, default)": Detector2D(),
        "coco-ssd (full image only)": Detector2D(coco_tiles_x=1, coco_tiles_y=1),
        "oracle (projected ground truth)": Detector2D(backend="oracle"),
    }
    for name, weights in (("grounding-dino", args.grounding_dino), ("owlv2", args.owlv2)):
        for device in _devices() if weights else []:
            configs[f"{name} ({device})"] = Detector2D(backend=name, weights=weights, device=device)
    out = {}
    for name, resource in configs.items():
        model = resource.get()
        model.detect(views[:1])  # warm-up (graph init, allocations)
        seconds = best_of(lambda: model.detect(views), args.repeats)
        out[name] = {"ms_per_image": round(1000 * seconds / len(views), 1), "boxes": sum(len(d) for d in model.detect(views))}
    skipped = [n for n, w in (("grounding-dino", args.grounding_dino), ("owlv2", args.owlv2)) if not w]
    return {"detectors": out, "detectors_skipped_no_weights": skipped}


def time_segmenters(views: list, args: argparse.Namespace) -> dict:
    boxes = {v.camera: d.boxes for v, d in zip(views, Detector2D(score_threshold=0.3).get().detect(views))}
    n = sum(len(b) for b in boxes.values())
    configs = {"grabcut (crop 256 px, 3 iterations, default)": Segmenter(), "grabcut (crop 128 px)": Segmenter(grabcut_crop_px=128),
               "box": Segmenter(backend="box")}
    for device in _devices() if args.sam else []:
        configs[f"sam ({device})"] = Segmenter(backend="sam", weights=args.sam, device=device)
    out = {}
    for name, resource in configs.items():
        model = resource.get()
        seconds = best_of(lambda: [model.segment(v.image, boxes[v.camera]) for v in views], args.repeats)
        out[name] = {"ms_per_box": round(1000 * seconds / n, 1), "ms_per_image": round(1000 * seconds / len(views), 1)}
    return {"segmenters": out, "boxes_segmented": n, "segmenter_boxes_from": "coco-ssd at score >= 0.3",
            "segmenters_skipped_no_weights": [] if args.sam else ["sam"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grounding-dino", default="", help="GroundingDINO weights directory")
    parser.add_argument("--owlv2", default="", help="OWLv2 weights directory")
    parser.add_argument("--sam", default="", help="SAM weights directory")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        log_path = import_nusc_sample(SAMPLE, tmp, scene_name="scene-0061")[0].path
        with SceneLog(log_path) as log:
            views = camera_views(log, 0)
    figures = {"data": f"nuScenes scene-0061 keyframe 0, {len(views)} cameras, {views[0].size[0]}x{views[0].size[1]}",
               "devices": _devices(), "gpu": "not available" if _devices() == ["cpu"] else "cuda",
               **time_detectors(views, args), **time_segmenters(views, args)}
    path = write_results("labeling_2d", figures)
    print(path.read_text())


if __name__ == "__main__":
    main()
