"""The offline default labeling path on the real nuScenes keyframe: wall time and quality per 2D setting.

Per setting: coco-ssd on the 6 cameras, the segmenter on every detection, then the 3D stages
with the default LabelingConfig (study_label_quality.label_scene), scored with the project's
evaluator (nuScenes mAP / NDS, class-agnostic AP). Times are the best of `--repeats` runs, for
the 2D stage (detection + segmentation: the models) and the 3D stages separately, on this
machine's cores. The first row is the previous default (GrabCut 256 px, one thread).

    python bench/bench_offline_keyframe.py --nuscenes ../shared/data/nuscenes-scene0061-kf0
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
from bench.study_label_quality import keyframe_masks, score  # noqa: E402
from cm3d_pipeline.labeling.config import LabelingConfig  # noqa: E402
from cm3d_pipeline.sensors.reader import SceneLog  # noqa: E402
from resources.models import Detector2D, Segmenter  # noqa: E402

SETTINGS = {
    "grabcut 256 px, 1 thread (previous default)": {"backend": "grabcut", "grabcut_crop_px": 256, "grabcut_threads": 1},
    "grabcut 256 px, all cores": {"backend": "grabcut", "grabcut_crop_px": 256},
    "grabcut 128 px, all cores": {"backend": "grabcut", "grabcut_crop_px": 128},
    "grabcut 96 px, all cores": {"backend": "grabcut", "grabcut_crop_px": 96},
    "grabcut 80 px, all cores": {"backend": "grabcut", "grabcut_crop_px": 80},
    "grabcut 64 px, all cores": {"backend": "grabcut", "grabcut_crop_px": 64},
    "box": {"backend": "box"},
}


def run_setting(log_path: Path, detector: object, settings: dict, repeats: int) -> tuple[dict, float]:
    """masks of every keyframe and the best 2D (detection + segmentation) seconds per keyframe."""
    segmenter = Segmenter(**settings).build()
    best_2d = float("inf")
    for _ in range(repeats):
        with SceneLog(log_path) as log:
            start = time.perf_counter()
            masks = keyframe_masks(log, detector, segmenter)
            best_2d = min(best_2d, (time.perf_counter() - start) / log.num_keyframes)
    return masks, best_2d


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nuscenes", type=Path, default=Path(__file__).resolve().parents[2] / "shared/data/nuscenes-scene0061-kf0")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--settings", default="", help="semicolon-separated setting names (default: all)")
    args = ap.parse_args()
    from cm3d_pipeline.importers.nusc_sample import import_nusc_sample

    out_dir = Path(tempfile.mkdtemp(prefix="cm3d_offline_"))
    log_path = Path(import_nusc_sample(args.nuscenes, out_dir)[0].path)
    detector = Detector2D().build()  # the offline default: coco-ssd, full image + 2x1 tiles
    wanted = [s.strip() for s in args.settings.split(";") if s.strip()] or list(SETTINGS)
    rows = {}
    for name in wanted:
        masks, seconds_2d = run_setting(log_path, detector, SETTINGS[name], args.repeats)
        start = time.perf_counter()
        quality = score([log_path], masks, LabelingConfig())
        seconds_3d = time.perf_counter() - start
        rows[name] = {"seconds_2d": round(seconds_2d, 2), "seconds_3d_and_eval": round(seconds_3d, 2),
                      "seconds_total": round(seconds_2d + seconds_3d, 2), "detections": sum(m.num_rows for m in masks.values()),
                      **{k: quality[k] for k in ("mAP", "NDS", "mATE", "mAOE", "agnostic_AP")}}
        print(f"{name:45s} 2D {seconds_2d:6.2f} s  3D {seconds_3d:5.2f} s  mAP {quality['mAP']:.3f}  NDS {quality['NDS']:.3f}  "
              f"class-agnostic {quality['agnostic_AP']:.3f}", flush=True)
    write_results("offline_keyframe", {"data": f"{args.nuscenes.name}, 6 cameras 1600x900", "cores": os.cpu_count(),
                                       "detector": "coco-ssd (full image + 2x1 tiles)", "labeling": "LabelingConfig() defaults",
                                       "rows": rows})


if __name__ == "__main__":
    main()
