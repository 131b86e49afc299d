"""`cm3d demo`: the offline end-to-end demo on synthetic scenes, run through Dagster.

It generates seeded synthetic scenes into <out>/logs, registers them as partitions on a
persistent local Dagster instance in <out>/dagster, materializes every stage that exists for
every frame, and prints what was produced. Afterwards `dagster dev` on the same folders shows
the runs and assets (the command to do so is printed).
"""

from __future__ import annotations

import argparse
import logging
import shutil
import time
from collections import Counter
from pathlib import Path

from cm3d_pipeline import paths

logger = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=None,
                        help="demo folder (default: $CM3D_HOME/demo, CM3D_HOME defaulting to ~/.cm3d)")
    parser.add_argument("--scenes", type=int, default=2, help="number of synthetic scenes (default 2)")
    parser.add_argument("--keyframes", type=int, default=None, help="keyframes per scene (default: the generator's)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic world (default 0)")


def run(args: argparse.Namespace) -> int:
    import dagster as dg

    from cm3d_pipeline.labelstore import LabelStore
    from cm3d_pipeline.local_runs import run_scenes
    from cm3d_pipeline.synth import SynthConfig, generate_scenes

    if args.scenes < 1:
        raise SystemExit("cm3d demo: --scenes must be at least 1")
    out = (args.out or paths.data_root() / "demo").expanduser().resolve()
    log_dir, label_dir, dagster_home = out / "logs", out / "labels", out / "dagster"
    for folder in (log_dir, label_dir):  # the demo's own outputs; regenerated from the seed
        if folder.exists():
            shutil.rmtree(folder)
    dagster_home.mkdir(parents=True, exist_ok=True)
    (dagster_home / "dagster.yaml").touch()

    config = SynthConfig().with_overrides(num_keyframes=args.keyframes)
    start = time.perf_counter()
    logs = generate_scenes(log_dir, args.scenes, seed=args.seed, config=config)
    print(f"generated {len(logs)} synthetic scenes in {time.perf_counter() - start:.1f} s -> {log_dir}")

    instance = dg.DagsterInstance.from_config(str(dagster_home))
    results = run_scenes(instance, log_dir, label_dir, log_level="DEBUG" if args.verbose else "WARNING")
    store = LabelStore(label_dir)
    for result in results:
        manifest = store.read("scene_manifest", result.scene)
        gt = store.read("scene_ground_truth", result.scene)
        classes = Counter(gt.column("class").to_pylist())
        print(f"scene {result.scene}: {manifest['num_keyframes']} keyframes, {manifest['num_sweeps']} sweeps, "
              f"{len(manifest['cameras'])} cameras, {manifest['num_lanes']} lanes; {gt.num_rows} ground-truth boxes "
              f"({', '.join(f'{c} {n}' for c, n in sorted(classes.items()))}); {len(result.run_ids)} Dagster runs in {result.seconds:.1f} s")
    stored = sum(1 for _ in label_dir.rglob("*") if _.is_file())
    print(f"label store: {stored} files under {label_dir}")
    print("browse the runs and assets with:")
    print(f"  CM3D_HOME={out} DAGSTER_HOME={dagster_home} dagster dev -w workspace.yaml")
    return 0
