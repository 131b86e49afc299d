"""The whole labeling DAG per frame through the runs `cm3d label` launches, per instance backend.

Synthetic scenes at nuScenes size (6 cameras 1600x900, ~30k points per sweep, 3 sweeps per
keyframe, 40 keyframes per scene as nuScenes scenes have) with the cheapest backends (oracle
detector, box segmenter), so the figures are the pipeline's own cost, not a model's. For each
instance backend (SQLite, and the PostgreSQL of deploy/dagster.yaml on a throwaway local server
started as the deployment tests start it) and each size (default 1 and 3 scenes) it runs
`local_runs.run_scenes` (per scene: the ingest run, one frames run over all its keyframes, the
rollup run) on a fresh instance and reports:

- wall per frame, and the marginal wall per frame between the smallest and the largest size;
- compute per stage per frame, timed inside the asset and check functions (`compute_s` in their
  metadata, assets/timing.py) less the `add_asset_metadata` calls they make (Dagster's
  bookkeeping: timed here), and the label store's reads and writes done by the IO manager
  (timed here), so that event writes are separated from work;
- Dagster's share = 1 - (compute + IO-manager time) / wall, per size and on the marginal;
- events per frame by type, every run and kind counted; and the asset-check executions by status.

Scene generation is not timed; scenes past the first `--distinct` are byte copies under their own
names (each a scene of its own to the pipeline).

    python bench/bench_pipeline.py [--scenes 1,3] [--keyframes 40] [--backends sqlite,postgres]
                                   [--width 1600 --height 900] [--distinct 1] [--unpooled]

Writes bench/results/pipeline.json (pipeline_<W>x<H>.json at another image size; `_unpooled`
appended with --unpooled).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from collections import Counter, defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench._common import write_results  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
MAX_COPIES = 10  # per generated scene: ~20 boxes per keyframe x copies must stay under the evaluator's 500 per sample


class CallTimer:
    """Seconds spent in some methods of a class, by the asset of their context argument."""

    def __init__(self, cls: type, names: tuple[str, ...]) -> None:
        self.cls, self.names = cls, names
        self.seconds: dict[str, float] = defaultdict(float)

    @contextmanager
    def installed(self) -> Iterator["CallTimer"]:
        originals = {name: getattr(self.cls, name) for name in self.names}

        def wrap(name: str):
            def method(obj, context, *args, **kwargs):
                start = time.perf_counter()
                try:
                    return originals[name](obj, context, *args, **kwargs)
                finally:
                    key = getattr(context, "asset_key", None) if not isinstance(context, dict) else None
                    key = key or getattr(obj, "asset_key", None)
                    self.seconds["/".join(key.path) if key is not None else "?"] += time.perf_counter() - start
            return method

        for name in self.names:
            setattr(self.cls, name, wrap(name))
        try:
            yield self
        finally:
            for name, original in originals.items():
                setattr(self.cls, name, original)


def io_timer() -> CallTimer:
    """The label-store IO manager's handle_output / load_input (work: reading and writing values)."""
    from resources.label_store import LabelStoreIOManager

    return CallTimer(LabelStoreIOManager, ("handle_output", "load_input"))


def metadata_timer() -> CallTimer:
    """`add_asset_metadata` calls (Dagster's bookkeeping, though made inside the asset functions)."""
    import dagster as dg

    return CallTimer(dg.AssetExecutionContext, ("add_asset_metadata",))


def compute_seconds(instance, run_ids: list[str]) -> dict[str, float]:
    """Seconds of compute per stage (asset, or `<asset>_checks`), from the `compute_s` metadata
    the functions record: once per step (every partition of a run carries the same figure)."""
    import dagster as dg

    from assets.timing import COMPUTE_KEY

    out: dict[str, float] = defaultdict(float)
    for run_id in run_ids:
        seen: set[str] = set()
        for record in instance.all_logs(run_id, of_type={dg.DagsterEventType.ASSET_MATERIALIZATION,
                                                          dg.DagsterEventType.ASSET_CHECK_EVALUATION}):
            event = record.dagster_event
            data = event.event_specific_data
            if event.event_type == dg.DagsterEventType.ASSET_MATERIALIZATION:
                metadata, stage = data.materialization.metadata, data.materialization.asset_key.path[-1]
            else:
                metadata, stage = data.metadata, f"{data.asset_key.path[-1]}_checks"
            if COMPUTE_KEY in metadata and stage not in seen:
                seen.add(stage)
                out[stage] += float(metadata[COMPUTE_KEY].value)
    return dict(out)


def event_counts(instance) -> Counter:
    """Events of every run in the instance, by type."""
    counts: Counter = Counter()
    for run in instance.get_runs():
        for record in instance.all_logs(run.run_id):
            counts[record.dagster_event.event_type_value if record.dagster_event else "LOG_MESSAGE"] += 1
    return counts


def check_statuses(instance) -> dict[str, Counter]:
    """Asset-check executions in the instance by status (PLANNED ones never resolved) and, for
    those that did not succeed, by status and check name."""
    from cm3d_pipeline.orchestration import definitions as d

    counts: Counter = Counter()
    unsuccessful: Counter = Counter()
    for key in d.code_location().resolve_asset_graph().asset_check_keys:
        for record in instance.event_log_storage.get_asset_check_execution_history(key, limit=10_000):
            counts[record.status.value] += 1
            if record.status.value != "SUCCEEDED":
                unsuccessful[f"{record.status.value} {key.name}"] += 1
    return {"by_status": counts, "not_succeeded": unsuccessful}


@contextmanager
def sqlite_instance(root: Path, tag: str, overrides: dict | None = None) -> Iterator:
    """A fresh SQLite instance under root; `overrides`: dagster.yaml sections on top (e.g. compute_logs)."""
    import dagster as dg

    folder = root / f"dagster-{tag}"
    folder.mkdir(parents=True)
    with dg.instance_for_test(temp_dir=str(folder), overrides=overrides) as instance:
        yield instance


@contextmanager
def postgres_server() -> Iterator:
    """A throwaway PostgreSQL cluster (tests/servers.py, as the deployment tests start it)."""
    from tests.servers import PostgresServer, postgres_bin_dir

    bin_dir = postgres_bin_dir()
    if bin_dir is None:
        raise SystemExit("no PostgreSQL server binaries under /usr/lib/postgresql/*/bin (apt-get install postgresql)")
    server = PostgresServer(bin_dir).start()
    try:
        yield server
    finally:
        server.stop()


@contextmanager
def postgres_instance(server, root: Path, tag: str, overrides: dict | None = None) -> Iterator:
    """The instance of deploy/dagster.yaml on a fresh database of `server`; `overrides`: sections on top."""
    import dagster as dg
    import yaml

    db = f"bench_{tag}"
    server.create_database(db)
    home = root / f"dagster-home-{tag}"
    home.mkdir(parents=True)
    shutil.copyfile(REPO / "deploy" / "dagster.yaml", home / "dagster.yaml")
    if overrides:
        config = yaml.safe_load((home / "dagster.yaml").read_text())
        (home / "dagster.yaml").write_text(yaml.safe_dump({**config, **overrides}))
    saved = {k: os.environ.get(k) for k in server.env(db)}
    os.environ.update(server.env(db))
    try:
        instance = dg.DagsterInstance.from_config(str(home))
        try:
            yield instance
        finally:
            instance.dispose()
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def make_logs(root: Path, scenes: int, keyframes: int, width: int, height: int, seed: int, distinct: int) -> float:
    """Write `scenes` logs under root/logs (copies past `distinct`); return the generation seconds."""
    from cm3d_pipeline.synth import SynthConfig, generate_scene

    config = SynthConfig().with_overrides(num_keyframes=keyframes, image_width=width, image_height=height)
    start = time.perf_counter()
    (root / "logs").mkdir(parents=True, exist_ok=True)
    for i in range(scenes):
        path = root / "logs" / f"bench-{i:04d}.mcap"
        if path.exists():
            continue
        if i >= distinct:
            shutil.copyfile(root / "logs" / f"bench-{i % distinct:04d}.mcap", path)
        else:
            generate_scene(path, config, seed=seed + i, name=f"bench-{i:04d}")
    return time.perf_counter() - start


def measure(instance, logs: Path, labels: Path, keyframes: int) -> dict:
    """Label every log of `logs` through Dagster on `instance`; the figures of that run."""
    from cm3d_pipeline.orchestration.local_runs import run_scenes
    from resources.models import Detector2D, Segmenter

    models = {"detector": Detector2D(backend="oracle"), "segmenter": Segmenter(backend="box")}
    with io_timer().installed() as io, metadata_timer().installed() as meta:
        start = time.perf_counter()
        results = run_scenes(instance, logs, labels, resources=models, log_level="CRITICAL")
        wall = time.perf_counter() - start
    compute = compute_seconds(instance, [run_id for r in results for run_id in r.run_ids])
    for stage, seconds in meta.seconds.items():  # made inside the functions, but Dagster's work
        compute[stage] = compute.get(stage, 0.0) - seconds
    events = event_counts(instance)
    frames = len(results) * keyframes
    work = sum(compute.values()) + sum(io.seconds.values())
    return {
        "frames": frames, "scenes": len(results), "wall_s": round(wall, 2), "ms_per_frame": round(1000 * wall / frames, 1),
        "compute_ms_per_frame": round(1000 * sum(compute.values()) / frames, 1),
        "io_manager_ms_per_frame": round(1000 * sum(io.seconds.values()) / frames, 1),
        "add_asset_metadata_ms_per_frame": round(1000 * sum(meta.seconds.values()) / frames, 1),
        "dagster_share": round(1 - work / wall, 3), "work_s": round(work, 2),
        "events_per_frame": round(sum(events.values()) / frames, 2),
        "events_per_frame_by_type": {k: round(v / frames, 2) for k, v in events.most_common()},
        "check_executions": {k: dict(v) for k, v in check_statuses(instance).items()},
        "compute_ms_per_frame_by_stage": {k: round(1000 * v / frames, 1) for k, v in sorted(compute.items(), key=lambda kv: -kv[1])},
        "io_manager_ms_per_frame_by_asset": {k: round(1000 * v / frames, 1)
                                             for k, v in sorted(io.seconds.items(), key=lambda kv: -kv[1])},
    }


def marginal(small: dict, large: dict) -> dict:
    """Wall and Dagster's share per frame between two sizes (fixed costs cancel)."""
    frames = large["frames"] - small["frames"]
    wall = large["wall_s"] - small["wall_s"]
    work = large["work_s"] - small["work_s"]
    return {"between_frames": [small["frames"], large["frames"]], "ms_per_frame": round(1000 * wall / frames, 1),
            "dagster_share": round(1 - work / wall, 3)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", default="1,3", help="comma-separated sizes in scenes (default 1,3)")
    parser.add_argument("--keyframes", type=int, default=40, help="keyframes per scene (default 40)")
    parser.add_argument("--backends", default="sqlite,postgres", help="instance backends: sqlite, postgres (default both)")
    parser.add_argument("--width", type=int, default=1600)
    parser.add_argument("--height", type=int, default=900)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--distinct", type=int, default=1, help="scenes generated; the rest are copies (default 1)")
    parser.add_argument("--unpooled", action="store_true",
                        help="leave Dagster's one-connection-per-query Postgres storages as they come (the reference for "
                             "orchestration.bookkeeping.pooled_connections)")
    parser.add_argument("--name", default=None, help="results file name under bench/results (default: see above)")
    args = parser.parse_args(argv)
    if args.unpooled:
        from cm3d_pipeline.orchestration import local_runs

        local_runs.pooled_connections = lambda instance: None
    sizes = sorted(int(s) for s in args.scenes.split(",") if s.strip())
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    unknown = sorted(set(backends) - {"sqlite", "postgres"})
    if unknown:
        parser.error(f"unknown backends {unknown}: choose from sqlite, postgres")
    if -(-sizes[-1] // args.distinct) > MAX_COPIES:
        parser.error(f"--distinct {args.distinct} gives {-(-sizes[-1] // args.distinct)} copies of a scene: at most {MAX_COPIES} "
                     "(copies keep their sample tokens, and the all-scenes evaluation allows 500 boxes per sample)")
    figures: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="cm3d-bench-pipeline-") as tmp:
        root = Path(tmp)
        print(f"generating {sizes[-1]} scenes of {args.keyframes} keyframes ({args.distinct} distinct) ...", flush=True)
        generate_s = make_logs(root, sizes[-1], args.keyframes, args.width, args.height, args.seed, args.distinct)
        server_context = postgres_server() if "postgres" in backends else None
        server = server_context.__enter__() if server_context else None
        try:
            for backend in backends:
                runs = []
                for n in sizes:
                    tag = f"{backend}_{n}"
                    logs = root / f"logs-{n}"
                    logs.mkdir()
                    for i in range(n):
                        os.link(root / "logs" / f"bench-{i:04d}.mcap", logs / f"bench-{i:04d}.mcap")
                    context = sqlite_instance(root, tag) if backend == "sqlite" else postgres_instance(server, root, tag)
                    with context as instance:
                        run = measure(instance, logs, root / f"labels-{tag}", args.keyframes)
                    shutil.rmtree(root / f"labels-{tag}", ignore_errors=True)
                    shutil.rmtree(logs)
                    runs.append(run)
                    top = ", ".join(f"{k} {v}" for k, v in list(run["compute_ms_per_frame_by_stage"].items())[:5])
                    print(f"{backend} {run['frames']} frames: {run['ms_per_frame']} ms/frame wall, {run['compute_ms_per_frame']} "
                          f"compute + {run['io_manager_ms_per_frame']} IO manager, Dagster {run['dagster_share']:.0%}, "
                          f"{run['events_per_frame']} events/frame ({top})", flush=True)
                entry = {"sizes": runs}
                if len(runs) > 1:
                    entry["marginal"] = marginal(runs[0], runs[-1])
                    print(f"{backend} marginal {entry['marginal']['ms_per_frame']} ms/frame, "
                          f"Dagster {entry['marginal']['dagster_share']:.0%}", flush=True)
                figures[backend] = entry
        finally:
            if server_context:
                server_context.__exit__(None, None, None)
    name = ("pipeline" if (args.width, args.height) == (1600, 900) else f"pipeline_{args.width}x{args.height}") + \
        ("_unpooled" if args.unpooled else "")
    name = args.name or name
    path = write_results(name, {
        "setup": {"keyframes_per_scene": args.keyframes, "image": [args.width, args.height], "cameras": 6,
                  "distinct_scenes": args.distinct, "generate_s": round(generate_s, 1), "pooled_connections": not args.unpooled,
                  "detector": "oracle", "segmenter": "box",
                  "runs": "local_runs.run_scenes (ingest, frames, rollup per scene) on a fresh instance per size"},
        "backends": figures,
    })
    print(f"written to {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
