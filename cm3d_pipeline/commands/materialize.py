"""`cm3d materialize`: a Dagster asset selection over scenes, in the order the partitions need.

`dagster asset materialize` refuses a selection whose assets do not share one partitions
definition (e.g. `"*fused_pseudo_labels"` pulls in the per-scene `scene_manifest`). This runs
such a selection with the code location's resources, per scene: first the selected scene-level
assets, then the selected per-frame assets over the scene's frames in one run. Unpartitioned and
training assets are named with the command that runs them. A bad selection is one line.
"""

from __future__ import annotations

import argparse

from cm3d_pipeline import paths
from cm3d_pipeline.errors import Cm3dError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--select", required=True,
                        help='Dagster asset selection, e.g. "*fused_pseudo_labels", "tag:cm3d/frame_stage", "camera_detections+"')
    parser.add_argument("--scenes", default=None, help="comma-separated scenes (default: every log of the code location's log folder)")


def run(args: argparse.Namespace) -> int:
    import dagster as dg

    from assets.partitions import FRAMES, SCENES, register_scene_partitions
    from assets.run_order import frames_target, scene_target
    from cm3d_pipeline.orchestration import definitions as d
    from cm3d_pipeline.orchestration.local_runs import LocalRunner, quiet_run_config
    from cm3d_pipeline.orchestration.quiet import instance_home
    from cm3d_pipeline.scenes import select_scenes
    from cm3d_pipeline.sensors.reader import SceneLog

    graph = d.code_location().resolve_asset_graph()
    try:
        keys = dg.AssetSelection.from_string(args.select).resolve(graph)
    except Exception as exc:  # Dagster raises several types for parse errors and unknown keys
        frame_names = ", ".join(a.key.path[-1] for a in d.FRAME_ASSETS)
        raise Cm3dError(f"--select {args.select!r}: {str(exc).splitlines()[0]}; per-frame assets: {frame_names}; "
                        f'all of them: --select "tag:cm3d/frame_stage"') from exc
    by_key = {a.key: a for a in d.ALL_ASSETS if a.key in keys}
    scene_level = [a for a in by_key.values() if a.partitions_def == SCENES]
    per_frame = [a for a in by_key.values() if a.partitions_def == FRAMES and a in d.LABELING_ASSETS]
    others = sorted(k.path[-1] for k, a in by_key.items() if a not in scene_level and a not in per_frame)

    log_dir = paths.log_dir()
    found, scenes = select_scenes(log_dir, args.scenes)
    instance_home()
    counts = {}
    for scene in scenes:
        with SceneLog(found[scene].path) as log:
            counts[scene] = log.num_keyframes
    resources = d.build_resources()
    quiet = quiet_run_config("DEBUG" if args.verbose else "WARNING")
    with dg.DagsterInstance.get() as instance:  # disposed on return: no storage work left at exit
        register_scene_partitions(instance, counts)
        runner = LocalRunner(instance, resources)
        for scene in scenes:
            if scene_level:  # as the ingest and rollup steps address a scene, then as the frames step (assets.run_order)
                runner.materialize(scene_level, run_config=quiet, **scene_target(scene))
            if per_frame:
                runner.materialize(per_frame, run_config=quiet, **frames_target(scene, counts[scene]))
            print(f"{scene}: materialized {', '.join(a.key.path[-1] for a in scene_level + per_frame) or 'nothing'} "
                  f"over {counts[scene]} keyframes")
    if others:
        print(f"not run here (not per scene): {', '.join(others)}; run them with "
              f"dagster asset materialize -m cm3d_pipeline.definitions --select {','.join(others)}")
    return 0
