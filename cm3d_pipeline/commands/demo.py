"""`cm3d demo`: the offline end-to-end demo on synthetic scenes, run through Dagster.

It generates seeded synthetic scenes into <out>/logs, registers them as partitions on the
Dagster instance at $DAGSTER_HOME when it is set (e.g. a Postgres one, deploy/dagster.yaml),
else on a persistent local instance in <out>/dagster, materializes the whole labeling DAG for
every frame (2D detections and masks, sweeps, cuboids, NMS, BEV boxes, late fusion), the
per-scene metrics and exports, and prints what was produced. The 2D detector is the ORACLE
(projected ground truth with noise and misses): the offline COCO detector cannot see the
synthetic world's plain cuboids, so the demo measures the 3D stages, not a detector.
Afterwards `dagster dev` on the same folders shows the runs and assets (the command is printed).
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import time
from pathlib import Path

from cm3d_pipeline import paths
from cm3d_pipeline.failures import FrameFailure
from cm3d_pipeline.labeling.backends import DEFAULT_SEGMENTER, SEGMENTERS, WEIGHTED_SEGMENTERS
from cm3d_pipeline.orchestration.quiet import prepare_instance_home

logger = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=None,
                        help="demo folder (default: $CM3D_HOME/demo, CM3D_HOME defaulting to ~/.cm3d)")
    parser.add_argument("--scenes", type=int, default=2, help="number of synthetic scenes (default 2)")
    parser.add_argument("--keyframes", type=int, default=None, help="keyframes per scene (default: the generator's)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic world (default 0)")
    parser.add_argument("--segmenter", choices=[s for s in SEGMENTERS if s not in WEIGHTED_SEGMENTERS], default=DEFAULT_SEGMENTER,
                        help="box-prompted segmenter (default grabcut; box is faster and coarser)")


def classes_present(store: object, results: list) -> set[str]:
    """Classes with ground truth in the demo's scenes (the AP of the others is 0 by definition)."""
    return {c for r in results for c in store.read("scene_ground_truth", r.scene).column("class").to_pylist()}


def run(args: argparse.Namespace) -> int:
    import dagster as dg

    from cm3d_pipeline.labelstore import LabelStore
    from cm3d_pipeline.orchestration.local_runs import run_scenes
    from cm3d_pipeline.synth import SynthConfig, generate_scenes
    from resources.models import ORACLE_ERRORS, Detector2D, Segmenter
    from resources.settings_file import save_resource_settings

    if args.scenes < 1:
        raise SystemExit("cm3d demo: --scenes must be at least 1")
    out = (args.out or paths.data_root() / "demo").expanduser().resolve()
    log_dir, label_dir = out / "logs", out / "labels"
    for folder in (log_dir, label_dir):  # the demo's own outputs; regenerated from the seed
        if folder.exists():
            shutil.rmtree(folder)
    dagster_home = prepare_instance_home(os.environ.get("DAGSTER_HOME") or out / "dagster")

    config = SynthConfig().with_overrides(num_keyframes=args.keyframes)
    start = time.perf_counter()
    logs = generate_scenes(log_dir, args.scenes, seed=args.seed, config=config)
    print(f"generated {len(logs)} synthetic scenes in {time.perf_counter() - start:.1f} s -> {log_dir}")

    # ORACLE detections: ground truth projected with noise, misses and a few false positives.
    models = {"detector": Detector2D(backend="oracle", **ORACLE_ERRORS),
              "segmenter": Segmenter(backend=args.segmenter, grabcut_crop_px=128)}
    save_resource_settings(out, detector=models["detector"], segmenter=models["segmenter"])  # for `CM3D_HOME=out dagster dev`
    start = time.perf_counter()
    with dg.DagsterInstance.from_config(str(dagster_home)) as instance:
        results = run_scenes(instance, log_dir, label_dir, resources=models, log_level="DEBUG" if args.verbose else "WARNING")
    print(f"labeled {sum(r.num_frames for r in results)} keyframes through Dagster in {time.perf_counter() - start:.1f} s "
          f"(2D detector: ORACLE, projected ground truth with noise); runs in the instance at {dagster_home}")
    store = LabelStore(label_dir)
    for result in results:
        manifest = store.read("scene_manifest", result.scene)
        gt = store.read("scene_ground_truth", result.scene)
        labels = sum(t.num_rows for _, t in store.iter_frames("fused_pseudo_labels", result.scene) if not isinstance(t, FrameFailure))
        metrics = store.read("pseudo_label_eval", result.scene)
        export = store.read("scene_export", result.scene)
        print(f"scene {result.scene}: {manifest['num_keyframes']} keyframes, {manifest['num_sweeps']} sweeps, "
              f"{len(manifest['cameras'])} cameras, {manifest['num_lanes']} lanes; {gt.num_rows} ground-truth boxes, "
              f"{labels} pseudo-labels; mAP {metrics['mAP']:.3f} NDS {metrics['NDS']:.3f}; {result.seconds:.1f} s")
        print(f"  exports: {export['foxglove']} (open in Foxglove), {export['results_json']}")
    summary = store.read("pseudo_label_eval_all")
    print(f"pseudo-labels vs ground truth over {summary['scenes']} scenes: mAP {summary['mAP']:.3f}, NDS {summary['NDS']:.3f}, "
          f"mATE {summary['mATE']:.3f}, mASE {summary['mASE']:.3f}, mAOE {summary['mAOE']:.3f}")
    aps = summary["per_class_AP"]
    print("  AP per class (mean over 0.5/1/2/4 m): " + ", ".join(
        f"{c} {sum(v.values()) / len(v):.2f}" for c, v in aps.items() if c in classes_present(store, results)))
    stored = sum(1 for _ in label_dir.rglob("*") if _.is_file())
    print(f"label store: {stored} files under {label_dir}")
    print("browse the runs and assets with:")
    print(f"  CM3D_HOME={out} DAGSTER_HOME={dagster_home} dagster dev -w workspace.yaml")
    return 0
