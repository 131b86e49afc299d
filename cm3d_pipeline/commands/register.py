"""`cm3d register`: add the scenes of a log folder (and their frame keys) as Dagster partitions.

This is what scene_log_sensor does on a running deployment; use it before materializing
partitions by hand with `dagster asset materialize` when no daemon is running.
"""

from __future__ import annotations

import argparse
import os

from cm3d_pipeline import paths
from cm3d_pipeline.orchestration.quiet import prepare_instance_home


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--logs", default=None, help="folder or URL prefix of <scene>.mcap logs (default: $CM3D_HOME/logs)")


def run(args: argparse.Namespace) -> int:
    import dagster as dg

    from assets.partitions import register_scene_partitions
    from cm3d_pipeline.scenes import discover_logs
    from cm3d_pipeline.sensors.reader import SceneLog

    log_dir = paths.log_dir(args.logs)
    counts = {}
    for scene, log_file in discover_logs(log_dir).items():
        with SceneLog(log_file.path) as log:
            counts[scene] = log.num_keyframes
    if os.environ.get("DAGSTER_HOME"):
        prepare_instance_home(os.environ["DAGSTER_HOME"])  # created when missing, telemetry off when new
    with dg.DagsterInstance.get() as instance:
        register_scene_partitions(instance, counts)
        instance_root = instance.root_directory
    for scene, n in counts.items():
        print(f"{scene}: {n} keyframes -> partitions 000|{scene} ... {n - 1:03d}|{scene}")
    print(f"registered {len(counts)} scenes from {log_dir} in the Dagster instance at {instance_root}")
    return 0
