"""Sensor logs, labels and exports in an S3 bucket (moto's S3 server on 127.0.0.1, through s3fs).

`cm3d label --logs s3://... --labels s3://...` on logs uploaded to the bucket (with the Dagster
instance in Postgres, as on a deployment), two scenes' frames runs at once on the code
location's multiprocess executor over the bucket, `cm3d eval` and `cm3d export` on the bucket's
objects, range reads of a log, ETag versions in discovery, and whole-or-nothing writes.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import dagster as dg
import numpy as np
import pyarrow as pa
import pytest

from cm3d_pipeline.commands import cli
from cm3d_pipeline.labelstore import LabelStore, LabelStoreError
from cm3d_pipeline.scenes import discover_logs
from cm3d_pipeline.sensors.reader import SceneLog
from cm3d_pipeline.storage import as_path
from cm3d_pipeline.synth import SynthConfig, generate_scenes
from tests.conftest import REPO_ROOT
from tests.deploy.conftest import BUCKET, instance_home, pg_instance
from resources.models import Detector2D, Segmenter
from resources.settings_file import save_resource_settings
from tests.servers import PostgresServer, default_signals

pytestmark = pytest.mark.slow

SCENES = ["synth-0000", "synth-0001"]
LOGS = f"s3://{BUCKET}/drives/logs"
LABELS = f"s3://{BUCKET}/drives/labels"
EXPORTS = f"s3://{BUCKET}/drives/exports"


def _fs():
    import s3fs

    return s3fs.S3FileSystem(skip_instance_cache=True)


@pytest.fixture(scope="module")
def uploaded(s3_env: dict, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two synthetic logs (2 keyframes, 320x180) generated locally and uploaded under LOGS."""
    local = tmp_path_factory.mktemp("s3logs")
    generate_scenes(local, 2, seed=3, config=SynthConfig().with_overrides(num_keyframes=2, image_width=320, image_height=180))
    for scene in SCENES:
        _fs().put_file(str(local / f"{scene}.mcap"), f"{LOGS}/{scene}.mcap")
    return local


@pytest.fixture(scope="module")
def labeled(uploaded: Path, postgres: PostgresServer, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """`cm3d label` from the bucket into the bucket, its runs in a Postgres instance."""
    db = "cm3d_s3"
    postgres.create_database(db)
    home = tmp_path_factory.mktemp("s3home")
    instance_home(home)
    env = {**os.environ, **postgres.env(db), "DAGSTER_HOME": str(home), "CM3D_HOME": str(home / "data")}
    # The code location over the same bucket, with the models `cm3d label` is given below.
    save_resource_settings(home / "data", detector=Detector2D(backend="oracle"), segmenter=Segmenter(backend="box"))
    done = subprocess.run([sys.executable, "-m", "cm3d_pipeline.commands.cli", "label", "--logs", LOGS, "--labels", LABELS,
                           "--detector", "oracle", "--segmenter", "box"], env=env, capture_output=True, text=True,
                          timeout=600, cwd=REPO_ROOT)
    assert done.returncode == 0, done.stderr[-3000:]
    return {"stdout": done.stdout, "stderr": done.stderr, "db": db, "env": env, "home": home}


def test_cm3d_label_reads_logs_from_the_bucket_and_writes_labels_there(labeled: dict, postgres: PostgresServer) -> None:
    assert f"-> {LABELS}" in labeled["stdout"]
    output = labeled["stdout"] + labeled["stderr"]
    assert "Found credentials" not in output and "BlockCache" not in output  # botocore's and fsspec's INFO lines stay quiet
    store = LabelStore(LABELS)
    for scene in SCENES:
        assert store.frames("fused_pseudo_labels", scene) == ["000", "001"]
        assert sum(store.read("fused_pseudo_labels", scene, f).num_rows for f in ("000", "001")) > 10
        metrics = store.read("pseudo_label_eval", scene)
        assert metrics["evaluated"] and f"scene {scene}: 2 keyframes" in labeled["stdout"]
        assert f"mAP {metrics['mAP']:.3f}" in labeled["stdout"]
    keys = _fs().find(f"{BUCKET}/drives/labels")
    assert keys and not [k for k in keys if ".partial" in k or k.rsplit("/", 1)[-1].startswith(".")]
    exports = sorted(k.rsplit("/", 1)[-1] for k in _fs().ls(f"{BUCKET}/drives/exports"))
    assert exports == sorted(f"{s}{suffix}" for s in SCENES for suffix in ("_gt.json", "_pseudo_labels.mcap", "_results.json",
                                                                                      "_results_class_agnostic.json"))
    # The runs are rows in the Postgres instance.
    assert postgres.query(labeled["db"], "SELECT status, count(*) FROM runs GROUP BY status") == [("SUCCESS", 7)]


def test_two_scene_runs_at_once_on_the_multiprocess_executor_over_the_bucket(labeled: dict, postgres: PostgresServer,
                                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    store = LabelStore(LABELS)
    before = {s: [store.read("fused_pseudo_labels", s, f) for f in ("000", "001")] for s in SCENES}
    # One step process per run at a time: two runs on this 2-core machine already fill it.
    env = {**labeled["env"], "CM3D_LOGS": LOGS, "CM3D_LABELS": LABELS, "CM3D_EXECUTOR": "multiprocess",
           "CM3D_MAX_CONCURRENT_STEPS": "1"}
    procs = []
    for scene in SCENES:
        tags = {"dagster/asset_partition_range_start": f"000|{scene}", "dagster/asset_partition_range_end": f"001|{scene}",
                "cm3d/test": "concurrent"}
        # The last two stages of frames_job (and their checks): the rest reads the same bucket the same way.
        procs.append(subprocess.Popen(["dagster", "job", "execute", "-m", "cm3d_pipeline.definitions", "-j", "frames_job",
                                       "-o", "nms_cuboids,fused_pseudo_labels", "--tags", json.dumps(tags)], env=env, cwd=REPO_ROOT, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, text=True, preexec_fn=default_signals))
    outputs = [p.communicate(timeout=600)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outputs[0][-2000:] + outputs[1][-2000:]

    instance = pg_instance(postgres, labeled["db"], labeled["home"], monkeypatch)
    records = instance.get_run_records(dg.RunsFilter(tags={"cm3d/test": "concurrent"}))
    assert sorted(r.dagster_run.tags["dagster/asset_partition_range_start"] for r in records) == [f"000|{s}" for s in SCENES]
    assert all(r.dagster_run.status == dg.DagsterRunStatus.SUCCESS for r in records)
    a, b = records
    assert a.start_time < b.end_time and b.start_time < a.end_time, "the two scene runs did not overlap"
    for record in records:  # every step in its own worker process
        run_id = record.dagster_run.run_id
        workers = instance.get_records_for_run(run_id, of_type=dg.DagsterEventType.STEP_WORKER_STARTED).records
        steps = instance.get_records_for_run(run_id, of_type=dg.DagsterEventType.STEP_SUCCESS).records
        assert len(workers) == len(steps) >= 2
        assert {r.event_log_entry.step_key for r in steps} >= {"nms_cuboids", "fused_pseudo_labels"}
    # The same labels as cm3d label's in-process runs, rewritten in place in the bucket.
    for scene in SCENES:
        assert all(store.read("fused_pseudo_labels", scene, f).equals(t) for f, t in zip(("000", "001"), before[scene]))


def test_cm3d_eval_and_export_work_on_the_bucket(labeled: dict) -> None:
    scene = SCENES[0]
    metrics_url = f"{EXPORTS}/{scene}_metrics.json"
    # in this process: the bucket's AWS_* variables are in its environment (s3_env)
    assert cli.main(["eval", "--gt", f"{EXPORTS}/{scene}_gt.json", "--pred", f"{EXPORTS}/{scene}_results.json",
                     "--out", metrics_url]) == 0
    written = json.loads(_fs().cat_file(metrics_url.removeprefix("s3://")))
    # The exported files score what the pipeline's own evaluation stored for the scene.
    assert written["mAP"] == pytest.approx(LabelStore(LABELS).read("pseudo_label_eval", scene)["mAP"], abs=1e-9)

    out = f"s3://{BUCKET}/drives/export-again"
    assert cli.main(["export", "--format", "nuscenes", "--labels", LABELS, "--logs", LOGS, "--out", out, "--scenes", scene]) == 0
    again = json.loads(_fs().cat_file(f"{out}/{scene}_results.json".removeprefix("s3://")))
    first = json.loads(_fs().cat_file(f"{EXPORTS}/{scene}_results.json".removeprefix("s3://")))
    assert again["results"] == first["results"]


def test_a_log_in_the_bucket_is_read_by_range_requests(s3_env: dict, tmp_path: Path) -> None:
    """Opening a log and reading a keyframe fetches the summary and the chunks those reads need, not the file."""
    from mcap.reader import make_reader

    from cm3d_pipeline.storage import READ_BLOCK_BYTES

    generate_scenes(tmp_path, 1, seed=5, config=SynthConfig().with_overrides(num_keyframes=16, image_width=320, image_height=180))
    local = tmp_path / "synth-0000.mcap"
    _fs().put_file(str(local), f"{BUCKET}/ranges/synth-0000.mcap")
    with SceneLog(f"s3://{BUCKET}/ranges/synth-0000.mcap") as log, SceneLog(local) as expected:
        frame = log.keyframe(5)
        assert np.array_equal(frame.sweep.points, expected.keyframe(5).sweep.points)
        assert log.decode_image(frame.images["CAM_FRONT"]).shape == (180, 320, 3)
        fetched = log._file.cache.total_requested_bytes
        ref = expected.info.keyframes[5]
    times = [ref.lidar_timestamp_ns, *(t for t in ref.camera_timestamps_ns.values() if t is not None)]
    with open(local, "rb") as f:
        summary = make_reader(f).get_summary()
    start = summary.statistics.message_start_time
    windows = [(start, start + 1), (min(times), max(times) + 1)]  # static records, the keyframe
    chunks = summary.chunk_indexes
    needed = [c for c in chunks if any(c.message_start_time < hi and c.message_end_time >= lo for lo, hi in windows)]
    summary_bytes = local.stat().st_size - max(c.chunk_start_offset + c.chunk_length for c in chunks)
    assert len(needed) < len(chunks)
    bound = sum(c.chunk_length for c in needed) + summary_bytes + READ_BLOCK_BYTES * 2 * (len(needed) + 2)
    assert 0 < fetched <= bound < local.stat().st_size, (fetched, bound, local.stat().st_size)


def test_discovery_lists_the_prefix_and_versions_logs_by_etag(uploaded: Path) -> None:
    found = discover_logs(LOGS)
    assert sorted(found) == SCENES
    assert found[SCENES[0]].size == (uploaded / f"{SCENES[0]}.mcap").stat().st_size
    fs = _fs()
    fs.put_file(str(uploaded / f"{SCENES[1]}.mcap"), f"{BUCKET}/versions/logs/{SCENES[0]}.mcap")
    before = discover_logs(f"s3://{BUCKET}/versions/logs")[SCENES[0]].version
    fs.put_file(str(uploaded / f"{SCENES[0]}.mcap"), f"{BUCKET}/versions/logs/{SCENES[0]}.mcap")  # re-uploaded, other content
    assert discover_logs(f"s3://{BUCKET}/versions/logs")[SCENES[0]].version != before


def test_an_interrupted_write_leaves_no_object_under_the_final_key(s3_env: dict, monkeypatch: pytest.MonkeyPatch) -> None:
    import pyarrow.parquet as pq

    store = LabelStore(f"s3://{BUCKET}/interrupted")
    old = pa.table({"x": [1.0, 2.0]})
    store.write("frame_cuboids", old, scene="s", frame="000")

    def half_then_fail(table, where, *args, **kwargs):
        Path(where).write_bytes(b"PAR1 half a parquet file")
        raise KeyboardInterrupt("stage interrupted mid-write")

    monkeypatch.setattr(pq, "write_table", half_then_fail)
    for frame in ("000", "001"):  # replacing an object, and a new one
        with pytest.raises(KeyboardInterrupt):
            store.write("frame_cuboids", pa.table({"x": [9.0]}), scene="s", frame=frame)
    monkeypatch.undo()
    assert store.read("frame_cuboids", "s", "000").equals(old)
    assert store.find("frame_cuboids", "s", "001") is None
    assert sorted(k.rsplit("/", 1)[-1] for k in _fs().find(f"{BUCKET}/interrupted")) == ["000.parquet"]
    with pytest.raises(LabelStoreError, match="frame 001: nothing stored"):
        store.read("frame_cuboids", "s", "001")
