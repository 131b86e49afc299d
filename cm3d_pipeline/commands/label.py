"""`cm3d label`: label a folder of logs through Dagster on the instance at $DAGSTER_HOME.

Registers the logs as scene/frame partitions, materializes every per-frame stage and the scene
rollups (one frames run per scene, as the sensors would launch them), then prints per scene
the label counts and, where the log has ground truth, the pseudo-labels' mAP/NDS. A scene whose
log cannot be read or whose run fails is reported (FAILED, with the stage's error) and the others
go on; so is a keyframe that failed alone (damaged image or sweep: the file, topic and time), whose
scene's other keyframes are labeled. The exit code is then 1.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter

from cm3d_pipeline.classes import AGNOSTIC_CLASS
from cm3d_pipeline.errors import Cm3dError
from cm3d_pipeline.commands.overrides import add_set_argument, parse_overrides
from cm3d_pipeline.failures import FrameFailure
from cm3d_pipeline.labeling.backends import DEFAULT_DETECTOR, DEFAULT_SEGMENTER, DETECTORS, SEGMENTERS
from cm3d_pipeline.storage import as_path, exists_dir, is_remote


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--logs", required=True, help="folder or URL prefix (s3://bucket/logs) of <scene>.mcap logs")
    parser.add_argument("--labels", default=None, help="label store: a folder or URL prefix (default: $CM3D_HOME/labels)")
    parser.add_argument("--scenes", default=None, help="comma-separated scene names (default: every log in --logs)")
    parser.add_argument("--detector", choices=DETECTORS, default=DEFAULT_DETECTOR,
                        help=f"2D detector (default {DEFAULT_DETECTOR}, offline: both packaged COCO detectors pooled; "
                             "oracle = projected ground truth, synthetic data only)")
    parser.add_argument("--detector-weights", default="", help="model directory of grounding-dino / owlv2")
    parser.add_argument("--segmenter", choices=SEGMENTERS, default=DEFAULT_SEGMENTER, help=f"segmenter (default {DEFAULT_SEGMENTER})")
    parser.add_argument("--segmenter-weights", default="", help="model directory of sam")
    parser.add_argument("--device", default="auto", help="device of the 2D models (auto, cpu, cuda)")
    add_set_argument(parser, "nms.enabled=false")


def run(args: argparse.Namespace) -> int:
    import dagster as dg

    from cm3d_pipeline.labelstore import LabelStore
    from cm3d_pipeline.orchestration.local_runs import run_scenes
    from cm3d_pipeline.orchestration.quiet import instance_home
    from cm3d_pipeline.orchestration.roots import choose_roots
    from cm3d_pipeline.scenes import select_scenes
    from resources.labeling import LabelingSettings
    from resources.models import Detector2D, Segmenter

    log_dir = as_path(args.logs)
    log_dir = log_dir if is_remote(log_dir) else log_dir.resolve()
    if not exists_dir(log_dir):
        raise Cm3dError(f"--logs {log_dir} is not a folder or bucket prefix")
    found, scenes = select_scenes(log_dir, args.scenes)
    if not found:
        raise Cm3dError(f"--logs {log_dir} holds no <scene>.mcap logs")
    labeling = LabelingSettings.from_overrides(parse_overrides(args.overrides))
    labeling.build()  # a bad field fails here, naming it, before any run
    home, defaulted = instance_home()  # created when missing, telemetry off when new
    if defaulted:
        print(f"DAGSTER_HOME is not set: using {home}")
    models = {"detector": Detector2D(backend=args.detector, weights=args.detector_weights, device=args.device),
              "segmenter": Segmenter(backend=args.segmenter, weights=args.segmenter_weights, device=args.device),
              "labeling": labeling}
    start = time.perf_counter()
    with dg.DagsterInstance.get() as instance:  # disposed before the summary: no storage work left at exit
        label_dir = choose_roots(instance, log_dir, args.labels)  # the root the code location reads, or a one-line refusal
        results = run_scenes(instance, log_dir, label_dir, scenes, resources=models,
                             log_level="DEBUG" if args.verbose else "WARNING", keep_going=True)
        instance_root = instance.root_directory
    store = LabelStore(label_dir)
    done = [r for r in results if r.error is None]
    print(f"labeled {sum(r.num_frames for r in done)} keyframes of {len(done)} scenes in "
          f"{time.perf_counter() - start:.1f} s (detector {args.detector}, segmenter {args.segmenter}) -> {label_dir}")
    damaged_frames = 0
    for result in results:
        if result.error is not None:
            print(f"scene {result.scene}: FAILED: {result.error}")
            continue
        frames = dict(store.iter_frames("fused_pseudo_labels", result.scene))
        damaged = {k: v for k, v in frames.items() if isinstance(v, FrameFailure)}
        damaged_frames += len(damaged)
        for key, failure in damaged.items():
            print(f"scene {result.scene}, keyframe {key}: FAILED alone: {failure.line}")
        counts = Counter(c for t in frames.values() if not isinstance(t, FrameFailure) for c in t.column("class").to_pylist())
        line = (f"scene {result.scene}: {result.num_frames - len(damaged)} keyframes, {sum(counts.values())} pseudo-labels "
                f"({', '.join(f'{c} {n}' for c, n in counts.most_common())})")
        metrics = store.read("pseudo_label_eval", result.scene)
        agnostic_only = bool(counts) and set(counts) == {AGNOSTIC_CLASS}
        if metrics.get("evaluated"):
            scores = [] if agnostic_only else [f"; mAP {metrics['mAP']:.3f} NDS {metrics['NDS']:.3f}"]
            if "class_agnostic" in metrics:
                scores.append(f" class-agnostic mAP {metrics['class_agnostic']['mAP']:.3f}")
            line += ",".join(scores) + (" (no camera images: LiDAR-only, class-agnostic labels)" if agnostic_only else "")
        else:
            line += "; no ground truth"
        print(line + f"; {result.seconds:.1f} s")
    print(f"runs in the Dagster instance at {instance_root}; browse: dagster dev -w workspace.yaml")
    failed = [r.scene for r in results if r.error is not None]
    if failed:
        print(f"{len(failed)} of {len(results)} scenes failed ({', '.join(failed)}); the others are labeled", file=sys.stderr)
        return 1
    if damaged_frames:
        print(f"{damaged_frames} keyframes failed alone (damaged log data, named above); the others are labeled", file=sys.stderr)
        return 1
    return 0
