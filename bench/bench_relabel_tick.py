"""Benchmark: one relabel_schedule tick on an instance with many per-frame partitions.

Fills a fresh SQLite instance with the materializations a labelled deployment has (runless
events carrying the tags real runs record: code version, provenance, data version, input data
versions) for S scenes x F frames x the 8 per-frame assets, then times the staleness scan
(assets/staleness.py) that each tick runs, with everything current, and after one stage's
code version changed. Naive reference: one latest-materialization query per partition (timed on
a sample, scaled to all partitions). Writes bench/results/relabel_tick.json.

    python bench/bench_relabel_tick.py [--scenes 25] [--frames 40] [--naive-partitions 400]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_results  # noqa: E402

from cm3d_pipeline.orchestration.quiet import quiet_dagster  # noqa: E402

quiet_dagster()
import dagster as dg  # noqa: E402

from assets.partitions import frame_partition_key, register_scene_partitions  # noqa: E402
from assets.provenance import PROVENANCE_TAG, stage_provenance  # noqa: E402
from assets.staleness import get_input_data_version_tag, stale_scenes  # noqa: E402
from cm3d_pipeline.orchestration import definitions as d  # noqa: E402


def fill(instance: dg.DagsterInstance, scenes: list[str], frames: int, resources: dict) -> None:
    """Materializations of every per-frame asset of every frame, in dependency order, as runs record them."""
    import hashlib

    version: dict[tuple[str, str], str] = {}
    for scene in scenes:
        keys = [str(frame_partition_key(scene, i)) for i in range(frames)]
        for asset in d.FRAME_ASSETS:
            name = asset.key.path[-1]
            v = hashlib.sha1(f"{name}{scene}".encode()).hexdigest()[:16]
            tags = {"dagster/code_version": asset.code_versions_by_key[asset.key], "dagster/data_version": v,
                    PROVENANCE_TAG: stage_provenance(name, resources)}
            for parent in asset.asset_deps[asset.key]:
                if (parent.path[-1], scene) in version:
                    joined = "".join(version[(parent.path[-1], scene)] for _ in keys)
                    tags[get_input_data_version_tag(parent)] = hashlib.sha256(joined.encode()).hexdigest()
                else:
                    tags[get_input_data_version_tag(parent)] = "INITIAL"
            version[(name, scene)] = v
            for key in keys:
                instance.report_runless_asset_event(dg.AssetMaterialization(name, partition=key, tags=tags))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=25)
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--naive-partitions", type=int, default=400)
    args = parser.parse_args()
    resources = d.build_resources()
    scenes = [f"scene-{i:04d}" for i in range(args.scenes)]
    with tempfile.TemporaryDirectory() as home:
        (Path(home) / "dagster.yaml").write_text("telemetry:\n  enabled: false\n")
        instance = dg.DagsterInstance.from_config(home)
        register_scene_partitions(instance, {s: args.frames for s in scenes})
        start = time.perf_counter()
        fill(instance, scenes, args.frames, resources)
        fill_s = time.perf_counter() - start
        counts = {s: args.frames for s in scenes}
        start = time.perf_counter()
        current = stale_scenes(instance, d.FRAME_ASSETS, resources, counts)
        tick_s = time.perf_counter() - start
        from assets.lifting import nms_cuboids

        bumped = nms_cuboids.map_asset_specs(lambda spec: spec.replace_attributes(code_version="bumped"))
        assets = [bumped if a.key == nms_cuboids.key else a for a in d.FRAME_ASSETS]
        start = time.perf_counter()
        after_bump = stale_scenes(instance, assets, resources, counts)
        bump_s = time.perf_counter() - start
        # naive: one query per partition for its latest materialization's tags
        sample = [(a.key, str(frame_partition_key(s, i))) for s in scenes for i in range(args.frames) for a in d.FRAME_ASSETS]
        sample = sample[:args.naive_partitions]
        start = time.perf_counter()
        for key, partition in sample:
            instance.fetch_materializations(dg.AssetRecordsFilter(asset_key=key, asset_partitions=[partition]), limit=1)
        naive_s = (time.perf_counter() - start) / len(sample)
        partitions = args.scenes * args.frames * len(d.FRAME_ASSETS)
        results = {
            "scenes": args.scenes, "frames_per_scene": args.frames, "partitions": partitions,
            "fill_seconds": round(fill_s, 1), "tick_seconds": round(tick_s, 3),
            "tick_ms_per_1000_partitions": round(1000 * tick_s / partitions * 1000, 2),
            "stale_scenes_when_current": len(current),
            "tick_seconds_after_code_bump": round(bump_s, 3), "stale_scenes_after_code_bump": len(after_bump),
            "naive_seconds_per_partition": round(naive_s, 5), "naive_tick_seconds_estimate": round(naive_s * partitions, 1),
            "speedup_vs_naive": round(naive_s * partitions / tick_s, 1),
        }
    for key, value in results.items():
        print(f"{key}: {value}")
    write_results("relabel_tick", results)


if __name__ == "__main__":
    main()
