"""Benchmark: our vectorised nuScenes evaluation vs the devkit's accumulate/calc_ap/calc_tp path.

Both evaluate the same filtered boxes of a seeded synthetic case (cm3d_pipeline.evaluation.
synthetic: every class, noisy detections, duplicates, false positives):
  ours    accumulate_all (matching, TP errors, curves for 10 classes x 4 thresholds) + summarize;
  devkit  nuscenes.eval.detection.algo.accumulate for each class and threshold, then calc_ap and
          calc_tp with DetectionEval.evaluate's cone/barrier rules, into DetectionMetrics.
Also timed, not compared: parsing + validating the two JSON documents (ours), building the
devkit's DetectionBox objects, and our range/points filter. The script checks that mAP, NDS and
every TP error agree, prints the figures and writes bench/results/eval.json.

    python bench/bench_eval.py [--samples 6000] [--boxes 50] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_results  # noqa: E402

from cm3d_pipeline.evaluation.config import NUSCENES_DETECTION, TP_METRICS, UNDEFINED_TP_METRICS  # noqa: E402
from cm3d_pipeline.evaluation.filters import filter_boxes  # noqa: E402
from cm3d_pipeline.evaluation.loaders import parse_ground_truth, parse_predictions  # noqa: E402
from cm3d_pipeline.evaluation.metrics import summarize  # noqa: E402
from cm3d_pipeline.evaluation.nuscenes import accumulate_all  # noqa: E402
from cm3d_pipeline.evaluation.synthetic import SyntheticOptions, synthetic_case  # noqa: E402


def devkit_boxes(doc: dict, egos: dict, class_range: dict):
    """Filtered devkit `EvalBoxes` of a document (range from the ego, `num_pts == 0`)."""
    from nuscenes.eval.common.data_classes import EvalBoxes
    from nuscenes.eval.detection.data_classes import DetectionBox

    boxes = EvalBoxes()
    for token, records in doc["results"].items():
        ego = egos[token]
        made = [
            DetectionBox(
                sample_token=token, translation=tuple(r["translation"]), size=tuple(r["size"]),
                rotation=tuple(r["rotation"]), velocity=tuple(np.nan if v is None else v for v in r["velocity"]),
                ego_translation=tuple(r["translation"][i] - ego[i] for i in range(3)),
                num_pts=int(r.get("num_pts", -1)), detection_name=r["detection_name"],
                detection_score=float(r["detection_score"]), attribute_name=r["attribute_name"],
            )
            for r in records
        ]
        boxes.add_boxes(token, [b for b in made if b.ego_dist < class_range[b.detection_name] and b.num_pts != 0])
    return boxes


def devkit_metrics(gt, pred):
    """DetectionEval.evaluate's two steps, on filtered boxes."""
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.detection.algo import accumulate, calc_ap, calc_tp
    from nuscenes.eval.detection.data_classes import DetectionMetrics

    cfg = config_factory("detection_cvpr_2019")
    metrics = DetectionMetrics(cfg)
    for name in cfg.class_names:
        for th in cfg.dist_ths:
            md = accumulate(gt, pred, name, cfg.dist_fcn_callable, th)
            metrics.add_label_ap(name, th, calc_ap(md, cfg.min_recall, cfg.min_precision))
            if th == cfg.dist_th_tp:
                for metric in TP_METRICS:
                    undefined = metric in UNDEFINED_TP_METRICS.get(name, ())
                    metrics.add_label_tp(name, metric, np.nan if undefined else calc_tp(md, cfg.min_recall, metric))
    return metrics


def timed(fn):
    start = time.perf_counter()
    value = fn()
    return value, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=6000)
    parser.add_argument("--boxes", type=int, default=50, help="ground-truth boxes per sample (predictions ~ the same)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    options = SyntheticOptions(num_samples=args.samples, gt_per_sample=args.boxes, round_scores=True,
                               with_bike_racks=False)
    case, gen_s = timed(lambda: synthetic_case(args.seed, options))
    (gt, pred), parse_s = timed(lambda: (parse_ground_truth(case.gt_doc), parse_predictions(case.pred_doc)))
    ranges = NUSCENES_DETECTION.class_range
    (gt_set, pred_set), filter_s = timed(lambda: (filter_boxes(gt.boxes, gt.ego_positions, ranges)[0],
                                                  filter_boxes(pred.boxes, gt.ego_positions, ranges)[0]))
    ours, ours_s = timed(lambda: summarize(accumulate_all(gt_set, pred_set, NUSCENES_DETECTION), NUSCENES_DETECTION))
    egos = case.gt_doc["ego_translation"]
    (dk_gt, dk_pred), build_s = timed(lambda: (devkit_boxes(case.gt_doc, egos, ranges),
                                               devkit_boxes(case.pred_doc, egos, ranges)))
    theirs, devkit_s = timed(lambda: devkit_metrics(dk_gt, dk_pred))

    diffs = [abs(ours.mean_ap - theirs.mean_ap), abs(ours.nd_score - theirs.nd_score)]
    diffs += [abs(ours.tp_errors[m] - v) for m, v in theirs.tp_errors.items()]
    figures = {
        "samples": args.samples, "gt_per_sample": args.boxes, "seed": args.seed,
        "gt_boxes_evaluated": len(gt_set), "pred_boxes_evaluated": len(pred_set),
        "pred_boxes_in_file": len(pred.boxes),
        "ours_evaluate_s": ours_s, "devkit_evaluate_s": devkit_s, "speedup": devkit_s / ours_s,
        "ours_parse_validate_s": parse_s, "ours_filter_s": filter_s, "devkit_box_build_and_filter_s": build_s,
        "synthetic_generation_s": gen_s,
        "mAP": ours.mean_ap, "NDS": ours.nd_score, "max_abs_diff_vs_devkit": max(diffs),
        "numpy": np.__version__,
    }
    path = write_results("eval", figures)
    print(f"{args.samples} samples x {args.boxes} GT boxes: {len(gt_set)} GT / {len(pred_set)} predictions evaluated")
    print(f"  ours   (accumulate_all + summarize): {ours_s:8.3f} s")
    print(f"  devkit (accumulate/calc_ap/calc_tp): {devkit_s:8.3f} s   -> {devkit_s / ours_s:.0f}x")
    print(f"  ours parse+validate JSON {parse_s:.2f} s, filter {filter_s:.3f} s; "
          f"devkit box build+filter {build_s:.2f} s")
    print(f"  mAP {ours.mean_ap:.6f}  NDS {ours.nd_score:.6f}  max |ours - devkit| = {max(diffs):.2e}")
    print(f"  written to {path}")


if __name__ == "__main__":
    main()
