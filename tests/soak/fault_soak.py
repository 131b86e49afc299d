"""Fault-injection soak: many small synthetic drives, some damaged, through the sensors' runs.

    python -m tests.soak.fault_soak --scenes 200 --fault-rate 0.05 --out /tmp/soak

writes the report to bench/results/fault_soak.json (tests/soak/test_fault_soak.py runs a small
version in the default test run). What it does, in order:

1. Writes `scenes` logs: synthetic scenes (the first `distinct` generated, the rest copies
   under other names), of which a `fault_rate` share (at least one of each kind) are damaged
   by `cm3d_pipeline.synth.faults`: truncated, bit-flipped chunk, dropped topic, NaN points,
   corrupt JPEG, zero-byte file, a copy still growing, a bad name.
2. Ticks the discovery sensor (scene_log_sensor) and runs what it requests, as the daemon
   would: each ingest run, then the frames sensor's one run per scene, then the rollup run of
   each successful frames run. The growing copy is finished and the sensors tick again, then
   once more with nothing new.
3. `kill -9` of a frames run of a labeled scene after its first step, then the run again.
4. Two frames runs of one scene at once, in two processes.

Then it checks every good scene: all per-frame outputs stored and readable and unchanged since
step 2 (good outputs lost), no temporary file anywhere (partial files), every fault reported
exactly once with the outcome its kind must get (`EXPECTED`).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
RESULTS = REPO / "bench" / "results" / "fault_soak.json"

EXPECTED = {  # what the pipeline must do with a log of each fault kind
    "truncated": "waiting", "zero_byte": "waiting", "growing": "labeled",
    "bit_flip": "rejected", "dropped_topic": "rejected", "bad_name": "badly named",
    "nan_points": "frame failed alone", "corrupt_jpeg": "frame failed alone",  # the scene's other keyframes land
}
FRAME_FAULTS = ("nan_points", "corrupt_jpeg")  # a keyframe's own data: with one keyframe only, the run fails


def expected_outcome(kind: str, keyframes: int) -> str:
    """What a log of fault `kind` must get in a soak of `keyframes` keyframes per scene."""
    return "run failed" if kind in FRAME_FAULTS and keyframes == 1 else EXPECTED[kind]


@dataclass
class Soak:
    """The soak's folders, instance and what it has seen so far."""

    root: Path
    kinds: dict[str, str | None]  # log file name -> fault kind, None for a good log
    keyframes: int = 1  # per scene
    instance: Any = None
    log_cursor: str | None = None
    frames_cursor: str | None = None
    reports: list = field(default_factory=list)  # (log file name or scene, status) from the sensor's observations
    failures: dict[str, str] = field(default_factory=dict)  # scene -> why its run failed
    labeled: set[str] = field(default_factory=set)

    @property
    def logs(self) -> Path:
        return self.root / "logs"

    @property
    def labels(self) -> Path:
        return self.root / "labels"


def resources(root: Path) -> dict[str, object]:
    """The code location's resources on the soak's folders, with the fast offline 2D models."""
    from cm3d_pipeline.orchestration import definitions as d
    from resources.models import Detector2D, Segmenter

    return {**d.build_resources(log_dir=str(root / "logs"), label_root=str(root / "labels")),
            "detector": Detector2D(backend="oracle"), "segmenter": Segmenter(backend="box")}


def materialize(instance: Any, root: Path, selection: list, **kwargs: Any) -> Any:
    """One run of `selection` on the soak's resources, as the job of that selection would run it."""
    from cm3d_pipeline.orchestration.local_runs import materialize_selection, quiet_run_config

    return materialize_selection(instance, selection, resources(root),
                                 run_config=kwargs.pop("run_config", quiet_run_config("CRITICAL")), **kwargs)


def open_instance(root: Path) -> Any:
    import dagster as dg

    home = root / "dagster"
    home.mkdir(parents=True, exist_ok=True)
    if not (home / "dagster.yaml").exists():
        (home / "dagster.yaml").write_text("telemetry:\n  enabled: false\n")
    return dg.DagsterInstance.from_config(str(home))


# -- 1. the logs ----------------------------------------------------------------------------------
def write_logs(root: Path, *, scenes: int, fault_rate: float, seed: int, keyframes: int, distinct: int) -> dict[str, str | None]:
    """Write the soak's logs; returns file name -> fault kind (None: good). The growing copy's
    whole file is kept in `root/src` for `finish_growing`."""
    from cm3d_pipeline.synth import SynthConfig, generate_scene
    from cm3d_pipeline.synth.faults import FAULT_KINDS, inject

    config = SynthConfig().with_overrides(num_keyframes=keyframes, image_width=320, image_height=180)
    num_faults = min(scenes, max(len(FAULT_KINDS), math.ceil(fault_rate * scenes)))
    sources: list[Path] = []
    kinds: dict[str, str | None] = {}
    (root / "logs").mkdir(parents=True, exist_ok=True)
    for i in range(scenes):
        if i < distinct:
            sources.append(generate_scene(root / "src" / f"base-{i:04d}.mcap", config, seed=seed + i, name=f"base-{i:04d}"))
        src = sources[i % len(sources)]
        if i < num_faults:
            kind = FAULT_KINDS[i % len(FAULT_KINDS)]
            name = f"fault {kind} {i:04d}.mcap" if kind == "bad_name" else f"fault-{kind}-{i:04d}.mcap"
            inject(kind, src, root / "logs" / name)
            if kind == "growing":
                shutil.copyfile(src, root / "src" / name)
            kinds[name] = kind
        else:
            name = f"soak-{i:04d}.mcap"
            shutil.copyfile(src, root / "logs" / name)
            kinds[name] = None
    return kinds


def finish_growing(soak: Soak) -> None:
    from cm3d_pipeline.synth.faults import finish_copy

    for name, kind in soak.kinds.items():
        if kind == "growing":
            finish_copy(soak.root / "src" / name, soak.logs / name)


# -- 2. the sensors' runs -------------------------------------------------------------------------
def _tick(soak: Soak, sensor_name: str, cursor: str | None) -> Any:
    import dagster as dg

    from cm3d_pipeline.orchestration import definitions as d

    # the sensors read only the log store (direct invocation cannot set up the IO manager's nested resource)
    ctx = dg.build_sensor_context(instance=soak.instance, cursor=cursor, resources={"sensor_logs": resources(soak.root)["sensor_logs"]})
    result = d.code_location().get_sensor_def(sensor_name)(ctx)
    for request in result.dynamic_partitions_requests or []:  # what the daemon applies before launching
        soak.instance.add_dynamic_partitions(request.partitions_def_name, list(request.partition_keys))
    return result


def sensor_pass(soak: Soak) -> int:
    """One tick of each sensor and every run they request; returns the number of runs."""
    from assets.discovery import RANGE_START_TAG
    from cm3d_pipeline.orchestration import definitions as d
    from cm3d_pipeline.orchestration.local_runs import failure_message, quiet_run_config
    from resources.label_store import split_partition_key

    found = _tick(soak, "scene_log_sensor", soak.log_cursor)
    soak.log_cursor = found.cursor
    for event in found.asset_events or []:
        soak.reports.append((event.partition or Path(event.metadata["log"].value).name, event.metadata["status"].value))
    runs = 0
    for request in found.run_requests:  # ingest_job
        try:
            materialize(soak.instance, soak.root, d.SCENE_ASSETS, partition_key=request.partition_key)
        except Exception as exc:
            soak.failures[request.partition_key] = failure_message(exc)
        runs += 1
    frames = _tick(soak, "scene_frames_sensor", soak.frames_cursor)
    soak.frames_cursor = frames.cursor
    rollup = {**quiet_run_config("CRITICAL"), "ops": {"scene_export": {"config": {"export_dir": str(soak.root / "exports")}}}}
    for request in frames.run_requests:  # frames_job, then scene_rollup_job when it succeeded
        scene, _ = split_partition_key(request.tags[RANGE_START_TAG])
        runs += 1
        try:
            materialize(soak.instance, soak.root, d.FRAME_ASSETS, tags=request.tags)
        except Exception as exc:
            soak.failures[scene] = failure_message(exc)
            continue
        materialize(soak.instance, soak.root, d.ROLLUP_ASSETS, partition_key=scene, run_config=rollup)
        soak.labeled.add(scene)
        runs += 1
    return runs


# -- 3, 4. killed and concurrent runs -------------------------------------------------------------
def run_frames(root: Path, scene: str) -> None:
    """One frames_job run over all frames of `scene` (the subprocess of the kill and race steps)."""
    from assets.partitions import scene_frame_range_tags
    from cm3d_pipeline.orchestration import definitions as d
    from cm3d_pipeline.labelstore import LabelStore

    manifest = LabelStore(root / "labels").read("scene_manifest", scene)
    materialize(open_instance(root), root, d.FRAME_ASSETS, tags=scene_frame_range_tags(scene, manifest["num_keyframes"]))


def _frames_process(root: Path, scene: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen([sys.executable, "-m", "tests.soak.fault_soak", "frames", "--out", str(root), "--scene", scene],
                            cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def kill_mid_run(soak: Soak, scene: str, timeout_s: float = 300.0) -> dict:
    """Start a frames run of `scene`, `kill -9` it once its first step has written, run it again."""
    start = time.time()
    proc = _frames_process(soak.root, scene)
    written = []
    while proc.poll() is None and time.time() - start < timeout_s:
        written = [p for p in soak.labels.glob(f"*/{scene}/*") if p.stat().st_mtime > start]
        if written:
            break
        time.sleep(0.05)
    killed = proc.poll() is None
    if killed:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    left = [str(p) for p in soak.root.rglob("*.partial")]
    run_frames(soak.root, scene)  # the re-execution
    return {"scene": scene, "killed_mid_run": killed, "seconds_before_kill": round(time.time() - start, 2),
            "assets_rewritten_before_kill": sorted({p.parts[-3] for p in written}), "partials_left_by_kill": len(left)}


def concurrent_runs(soak: Soak, scene: str) -> dict:
    """Two frames runs of the same scene at once, in two processes."""
    start = time.time()
    procs = [_frames_process(soak.root, scene) for _ in range(2)]
    codes = [p.wait() for p in procs]
    errors = [p.stderr.read().strip().splitlines()[-1:] for p in procs if p.returncode]
    return {"scene": scene, "exit_codes": codes, "errors": errors, "seconds": round(time.time() - start, 2)}


# -- checks ---------------------------------------------------------------------------------------
def scene_digest(labels: Path, scene: str) -> tuple[str, list[str]]:
    """A digest of every per-frame output of `scene`, and the problems found (missing, unreadable)."""
    from cm3d_pipeline.orchestration import definitions as d
    from cm3d_pipeline.labelstore import LabelStore

    store = LabelStore(labels)
    problems = []
    try:
        frames = store.read("scene_manifest", scene)["frames"]
    except Exception as exc:
        return "", [f"{scene}: no manifest ({exc})"]
    h = hashlib.sha256()
    for asset in d.FRAME_ASSETS:
        name = asset.key.path[-1]
        stored = store.frames(name, scene)
        if stored != frames:
            problems.append(f"{scene}: {name} has frames {stored}, the scene {frames}")
        for frame in stored:
            try:
                value = store.read(name, scene, frame)
            except Exception as exc:
                problems.append(f"{scene}: {name} frame {frame} unreadable ({exc})")
                continue
            h.update(f"{name}/{frame}".encode())
            h.update(repr(value.to_pydict() if hasattr(value, "to_pydict") else value).encode())
    if store.find("pseudo_label_eval", scene) is None:
        problems.append(f"{scene}: no pseudo_label_eval")
    return h.hexdigest()[:16], problems


def _failed_frames(labels: Path, scene: str) -> dict[str, str]:
    """Keyframes of a scene whose pseudo-labels are failure records (damaged log data)."""
    from cm3d_pipeline.failures import FrameFailure
    from cm3d_pipeline.labelstore import LabelStore

    return {k: v.line for k, v in LabelStore(labels).iter_frames("fused_pseudo_labels", scene) if isinstance(v, FrameFailure)}


def fault_outcomes(soak: Soak) -> dict[str, dict]:
    """Per damaged log: its kind, what happened to it, how often it was reported."""
    out = {}
    for name, kind in soak.kinds.items():
        if kind is None:
            continue
        scene = name[: -len(".mcap")]
        reports = [status for key, status in soak.reports if key in (scene, name)]
        failed_alone = _failed_frames(soak.labels, scene) if scene in soak.labeled else {}
        why = soak.failures.get(scene) or "; ".join(failed_alone.values())
        if failed_alone:
            outcome = "frame failed alone"  # its failure record is the report
        elif scene in soak.labeled:
            outcome = "labeled"
        elif scene in soak.failures:
            outcome = "run failed"
        else:
            outcome = reports[-1] if reports else "ignored"
        out[name] = {"kind": kind, "outcome": outcome, "expected": expected_outcome(kind, soak.keyframes),
                     "reports": len(reports) + (scene in soak.failures) + bool(failed_alone), "why": why[:400]}
    return out


def run_soak(root: Path, *, scenes: int = 200, fault_rate: float = 0.05, seed: int = 0, keyframes: int = 2,
             distinct: int = 20, log: Any = print) -> dict:
    """Every step of the module docstring; returns the report."""
    t0 = time.perf_counter()
    if root.exists():
        shutil.rmtree(root)
    kinds = write_logs(root, scenes=scenes, fault_rate=fault_rate, seed=seed, keyframes=keyframes, distinct=min(distinct, scenes))
    good = sorted(n[: -len(".mcap")] for n, k in kinds.items() if k is None)
    log(f"wrote {len(kinds)} logs ({len(kinds) - len(good)} damaged) in {time.perf_counter() - t0:.1f} s")
    soak = Soak(root, kinds, keyframes=keyframes, instance=open_instance(root))
    t1 = time.perf_counter()
    runs = sensor_pass(soak)
    log(f"first pass: {runs} runs, {len(soak.labeled)} scenes labeled, {len(soak.failures)} runs failed, "
        f"{len(soak.reports)} logs reported ({time.perf_counter() - t1:.1f} s)")
    finish_growing(soak)
    runs += sensor_pass(soak)
    quiet_reports = len(soak.reports)
    runs += sensor_pass(soak)  # nothing new: no run, nothing reported again
    labeling_s = time.perf_counter() - t1
    digests = {scene: scene_digest(soak.labels, scene)[0] for scene in sorted(soak.labeled)}
    log(f"labeled {len(soak.labeled)} scenes in {labeling_s:.1f} s ({runs} runs)")
    kill = kill_mid_run(soak, good[0])
    log(f"kill -9: {kill}")
    race = concurrent_runs(soak, good[min(1, len(good) - 1)])
    log(f"two concurrent runs: {race}")
    lost, problems = [], []
    for scene in sorted(set(good) | soak.labeled):
        digest, found = scene_digest(soak.labels, scene)
        problems += found
        if found or digests.get(scene) != digest:
            lost.append(scene)
    partials = [str(p) for p in root.rglob("*.partial")]
    outcomes = fault_outcomes(soak)
    report = {
        "scenes": scenes, "good_scenes": len(good), "fault_rate": fault_rate, "keyframes_per_scene": keyframes,
        "distinct_scenes": min(distinct, scenes), "faults": dict(Counter(k for k in kinds.values() if k)),
        "scenes_labeled": len(soak.labeled), "scenes_expected_labeled": len(good) + sum(k == "growing" or (k in FRAME_FAULTS and keyframes > 1) for k in kinds.values()),
        "faults_reported": sum(o["reports"] > 0 for o in outcomes.values()),
        "faults_reported_once": sum(o["reports"] == 1 for o in outcomes.values()),
        "fault_outcomes_as_expected": sum(o["outcome"] == o["expected"] for o in outcomes.values()),
        "reports_on_the_quiet_tick": len(soak.reports) - quiet_reports,
        "good_outputs_lost": len(lost), "lost": lost, "problems": problems[:20],
        "partial_files": len(partials), "partials": partials[:20],
        "kill": kill, "concurrent": race, "runs": runs,
        "labeling_s": round(labeling_s, 1), "wall_s": round(time.perf_counter() - t0, 1),
        "outcomes": outcomes,
    }
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mode", nargs="?", default="soak", choices=("soak", "frames"),
                        help="soak (default); frames: one frames run of --scene (used by the soak itself)")
    parser.add_argument("--out", default="/tmp/cm3d-fault-soak", help="working folder (replaced)")
    parser.add_argument("--scenes", type=int, default=200)
    parser.add_argument("--fault-rate", type=float, default=0.05)
    parser.add_argument("--keyframes", type=int, default=2)
    parser.add_argument("--distinct", type=int, default=20, help="scenes generated; the others are copies")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scene", help="frames mode: the scene")
    args = parser.parse_args(argv)
    os.environ.setdefault("DAGSTER_HOME", str(Path(args.out) / "dagster"))
    if args.mode == "frames":
        run_frames(Path(args.out), args.scene)
        return 0
    report = run_soak(Path(args.out), scenes=args.scenes, fault_rate=args.fault_rate, seed=args.seed, keyframes=args.keyframes,
                      distinct=args.distinct)
    from cm3d_pipeline.atomic import atomic_write_json

    atomic_write_json(RESULTS, report)
    print(json.dumps({k: v for k, v in report.items() if k != "outcomes"}, indent=1))
    print(f"report: {RESULTS}")
    ok = (report["good_outputs_lost"] == 0 and report["partial_files"] == 0
          and report["fault_outcomes_as_expected"] == len(report["outcomes"]) == report["faults_reported_once"]
          and report["scenes_labeled"] == report["scenes_expected_labeled"])
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
