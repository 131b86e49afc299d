"""The whole labeling DAG per frame, through the runs the sensors launch (issue 13's yardstick).

Synthetic scenes at nuScenes size (6 cameras 1600x900, ~30k points per sweep, 3 sweeps per
keyframe) with the cheapest backends (oracle detector, box segmenter), so the figure is the
pipeline's own cost, not a model's. For each size (default 100 and 1,000 frames, as scenes of
10 keyframes) it runs `local_runs.run_scenes` (per scene: the ingest run, one frames run over all
its keyframes, the rollup run; then the summary run) on a fresh SQLite instance and reports:
wall per frame, step time per stage per frame (from the runs' STEP_START / STEP_SUCCESS events),
the orchestration share (wall minus step time), and the growth from the smallest to the largest
size (linear means the per-frame figures stay flat). Scene generation is not timed.

    python bench/bench_pipeline.py [--frames 100,1000] [--keyframes 10] [--width 1600 --height 900] [--distinct 10]

Writes bench/results/pipeline.json (pipeline_<W>x<H>.json at another image size).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench._common import write_results  # noqa: E402


def step_seconds(instance, run_ids) -> dict[str, float]:
    """Seconds per step key (op name) summed over the runs, from the event log."""
    import dagster as dg

    out: dict[str, float] = defaultdict(float)
    for run_id in run_ids:
        started: dict[str, float] = {}
        for record in instance.all_logs(run_id, of_type={dg.DagsterEventType.STEP_START, dg.DagsterEventType.STEP_SUCCESS,
                                                          dg.DagsterEventType.STEP_FAILURE}):
            step = record.step_key or ""
            if record.dagster_event.event_type == dg.DagsterEventType.STEP_START:
                started[step] = record.timestamp
            elif step in started:
                out[step] += record.timestamp - started.pop(step)
    return dict(out)


def measure(num_frames: int, keyframes: int, width: int, height: int, seed: int, distinct: int | None = None) -> dict:
    """Generate the scenes, label them through Dagster, and return the figures of that size.

    Args:
        distinct: scenes generated; the others are byte copies of them under their own names
            (every copy is a scene of its own to the pipeline: scenes are named by file), which
            keeps a 1,000-frame run's generation time to that of 100 frames.
    """
    import dagster as dg

    from cm3d_pipeline.orchestration.local_runs import run_scenes
    from cm3d_pipeline.synth import SynthConfig, generate_scene
    from resources.models import Detector2D, Segmenter

    num_scenes = max(1, num_frames // keyframes)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        config = SynthConfig().with_overrides(num_keyframes=keyframes, image_width=width, image_height=height)
        start = time.perf_counter()
        for i in range(num_scenes):
            path = root / "logs" / f"bench-{i:04d}.mcap"
            if distinct is not None and i >= distinct:
                shutil.copyfile(root / "logs" / f"bench-{i % distinct:04d}.mcap", path)
            else:
                generate_scene(path, config, seed=seed + i, name=f"bench-{i:04d}")
        generate_s = time.perf_counter() - start
        models = {"detector": Detector2D(backend="oracle"), "segmenter": Segmenter(backend="box")}
        with dg.instance_for_test() as instance:
            start = time.perf_counter()
            results = run_scenes(instance, root / "logs", root / "labels", resources=models, log_level="CRITICAL")
            wall = time.perf_counter() - start
            steps = step_seconds(instance, [run_id for r in results for run_id in r.run_ids])
    frames = num_scenes * keyframes
    step_total = sum(steps.values())
    return {
        "frames": frames, "scenes": num_scenes, "generate_s": round(generate_s, 1), "wall_s": round(wall, 1),
        "ms_per_frame": round(1000 * wall / frames, 1), "step_ms_per_frame": round(1000 * step_total / frames, 1),
        "orchestration_share": round(1 - step_total / wall, 3),
        "per_stage_ms_per_frame": {k: round(1000 * v / frames, 1) for k, v in sorted(steps.items(), key=lambda kv: -kv[1])},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", default="100,1000", help="comma-separated sizes in frames (default 100,1000)")
    parser.add_argument("--keyframes", type=int, default=10, help="keyframes per scene (default 10)")
    parser.add_argument("--width", type=int, default=1600)
    parser.add_argument("--height", type=int, default=900)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--distinct", type=int, default=None,
                        help="scenes generated per size; the rest are copies (default: all generated)")
    args = parser.parse_args(argv)
    sizes = [int(s) for s in args.frames.split(",") if s.strip()]
    runs = []
    for size in sizes:
        figures = measure(size, args.keyframes, args.width, args.height, args.seed, args.distinct)
        runs.append(figures)
        top = ", ".join(f"{k} {v}" for k, v in list(figures["per_stage_ms_per_frame"].items())[:6])
        print(f"{figures['frames']} frames: {figures['ms_per_frame']} ms/frame wall, {figures['step_ms_per_frame']} ms in steps, "
              f"orchestration {figures['orchestration_share']:.0%} ({top})", flush=True)
    growth = round(runs[-1]["ms_per_frame"] / runs[0]["ms_per_frame"], 2) if len(runs) > 1 else None
    name = "pipeline" if (args.width, args.height) == (1600, 900) else f"pipeline_{args.width}x{args.height}"
    path = write_results(name, {
        "setup": {"keyframes_per_scene": args.keyframes, "image": [args.width, args.height], "cameras": 6,
                  "distinct_scenes": args.distinct,
                  "detector": "oracle", "segmenter": "box", "runs": "local_runs.run_scenes (ingest, frames, rollup per scene)"},
        "sizes": runs, "ms_per_frame_growth_largest_vs_smallest": growth,
    })
    print(f"growth of ms/frame from {sizes[0]} to {sizes[-1]} frames: x{growth}; written to {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
