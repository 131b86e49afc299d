"""Dagster's part of a labeling run with one thing switched off and on, alternating.

`--compare shortcuts` (default): cm3d's bookkeeping shortcuts (cm3d_pipeline/orchestration/
bookkeeping.py, local_runs.LocalRunner): catalogue answers that were yes remembered
(`_remember_schema`), each dynamic-partition question answered once per run
(`partitions_fixed_for_run`), each selection's job built once, and SQLite's WAL databases
committing with synchronous=NORMAL. "off" is Dagster as it comes for those four (the pooled
connections and the copied SQLite run databases stay on in both: bench_pipeline.py measured them).
`--compare checks`: the asset-check steps in the runs ("on") or left out of every selection
("off"), i.e. what the checks' own steps cost Dagster. `--compare compute-logs`: Dagster's local
compute-log manager ("on", what shows a run's stdout in the UI; 4 helper processes per run) or
the NoOp one ("off"). `--compare bare`: both of those off at once, a bound on what the checks
and the compute logs leave. Each trial labels the same synthetic scenes (oracle detector, box masks) on
a fresh instance through `run_scenes`, with the trials of both modes alternating so that this
machine's drift hits both; Dagster's part = (wall - compute - IO manager) per frame, as in
bench_pipeline.py, fixed costs included.

    python bench/bench_bookkeeping.py [--compare shortcuts|checks|compute-logs|bare] [--backends sqlite,postgres]
                                      [--pairs 3] [--scenes 2] [--keyframes 40] [--width 320 --height 180]

Writes bench/results/bookkeeping.json (shortcuts) or bookkeeping_<compare>.json.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench import bench_pipeline as pipeline  # noqa: E402
from bench._common import write_results  # noqa: E402


@contextlib.contextmanager
def shortcuts(on: bool) -> Iterator[None]:
    """The four shortcuts as they are (on) or replaced by Dagster's own behaviour (off)."""
    from cm3d_pipeline.orchestration import bookkeeping, local_runs

    if on:
        yield
        return
    saved = (bookkeeping._remember_schema, bookkeeping._commit_without_fsync_in_wal, local_runs.partitions_fixed_for_run,
             local_runs.LocalRunner.job)
    build = local_runs.LocalRunner.job

    def rebuilt(runner: local_runs.LocalRunner, selection: list):
        runner.jobs.clear()  # built again for every run, as dagster.materialize does
        return build(runner, selection)

    bookkeeping._remember_schema = lambda storage, names: None
    bookkeeping._commit_without_fsync_in_wal = lambda connection, record: None
    local_runs.partitions_fixed_for_run = lambda instance: contextlib.nullcontext()
    local_runs.LocalRunner.job = rebuilt
    try:
        yield
    finally:
        (bookkeeping._remember_schema, bookkeeping._commit_without_fsync_in_wal, local_runs.partitions_fixed_for_run,
         local_runs.LocalRunner.job) = saved


@contextlib.contextmanager
def check_steps(on: bool) -> Iterator[None]:
    """The runs' selections with their asset checks (on, as cm3d runs them) or without (off)."""
    import dagster as dg

    from cm3d_pipeline.orchestration import local_runs

    if on:
        yield
        return
    saved = local_runs.LocalRunner.job

    def without_checks(runner: local_runs.LocalRunner, selection: list):
        key = ("without checks", *(item.key for item in selection))
        if key not in runner.jobs:
            chosen = dg.AssetSelection.assets(*[item.key for item in selection]).without_checks()
            runner.jobs[key] = local_runs.build_job(chosen, runner.resources)
        return runner.jobs[key]

    local_runs.LocalRunner.job = without_checks
    try:
        yield
    finally:
        local_runs.LocalRunner.job = saved


OFF = {"shortcuts": "Dagster's catalogue checks, a query per partition question, a job per run, SQLite synchronous=FULL",
       "checks": "every selection without its asset checks (no check steps, no check events)",
       "compute-logs": "Dagster's NoOpComputeLogManager instead of the local compute-log manager",
       "bare": "both: no asset-check steps and the NoOp compute-log manager (a bound on what is left)"}
NOOP_COMPUTE_LOGS = {"compute_logs": {"module": "dagster.core.storage.noop_compute_log_manager",
                                      "class": "NoOpComputeLogManager"}}
COMPARES = {"shortcuts": shortcuts, "checks": check_steps, "compute-logs": lambda on: contextlib.nullcontext(),
            "bare": check_steps}
OFF_OVERRIDES = {"compute-logs": NOOP_COMPUTE_LOGS, "bare": NOOP_COMPUTE_LOGS}  # instance settings of the "off" trials


def trial(backend: str, server, root: Path, logs: Path, tag: str, keyframes: int, overrides: dict | None = None) -> dict:
    context = (pipeline.sqlite_instance(root, tag, overrides) if backend == "sqlite"
               else pipeline.postgres_instance(server, root, tag, overrides))
    with context as instance:
        run = pipeline.measure(instance, logs, root / f"labels-{tag}", keyframes)
    dagster = run["ms_per_frame"] - run["compute_ms_per_frame"] - run["io_manager_ms_per_frame"]
    return {"ms_per_frame": run["ms_per_frame"], "compute_ms_per_frame": run["compute_ms_per_frame"],
            "dagster_ms_per_frame": round(dagster, 1), "dagster_share": run["dagster_share"],
            "events_per_frame": run["events_per_frame"]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--compare", default="shortcuts", choices=sorted(COMPARES),
                        help="what is switched off and on (default: cm3d's bookkeeping shortcuts)")
    parser.add_argument("--backends", default="sqlite,postgres")
    parser.add_argument("--pairs", type=int, default=3, help="alternating off/on pairs per backend (default 3)")
    parser.add_argument("--scenes", type=int, default=2)
    parser.add_argument("--keyframes", type=int, default=40)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=180)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    figures: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="cm3d-bench-bookkeeping-") as tmp:
        root = Path(tmp)
        pipeline.make_logs(root, args.scenes, args.keyframes, args.width, args.height, args.seed, args.scenes)
        server_context = pipeline.postgres_server() if "postgres" in backends else contextlib.nullcontext()
        with server_context as server:
            for backend in backends:
                trials: dict[str, list[dict]] = {"off": [], "on": []}
                for pair in range(args.pairs):
                    for mode in ("off", "on"):
                        overrides = OFF_OVERRIDES.get(args.compare) if mode == "off" else None
                        with COMPARES[args.compare](mode == "on"):
                            result = trial(backend, server, root, root / "logs", f"{backend}_{mode}_{pair}", args.keyframes,
                                           overrides)
                        trials[mode].append(result)
                        print(f"{backend} {mode} {pair + 1}/{args.pairs}: {result['ms_per_frame']} ms/frame wall, "
                              f"Dagster {result['dagster_ms_per_frame']} ms/frame ({result['dagster_share']:.0%})", flush=True)
                median = {mode: statistics.median(t["dagster_ms_per_frame"] for t in runs) for mode, runs in trials.items()}
                figures[backend] = {"trials": trials, "median_dagster_ms_per_frame": median,
                                    "ratio_on_over_off": round(median["on"] / median["off"], 3)}
                print(f"{backend}: Dagster's part {median['off']:.1f} -> {median['on']:.1f} ms/frame "
                      f"(x{figures[backend]['ratio_on_over_off']:.2f})", flush=True)
    path = write_results("bookkeeping" if args.compare == "shortcuts" else f"bookkeeping_{args.compare.replace('-', '_')}", {
        "setup": {"scenes": args.scenes, "keyframes_per_scene": args.keyframes, "image": [args.width, args.height], "cameras": 6,
                  "detector": "oracle", "segmenter": "box", "pairs": args.pairs, "compare": args.compare,
                  "off": OFF[args.compare]},
        "backends": figures,
    })
    print(f"written to {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
