"""A damaged keyframe costs only itself (its partitions record why, the scene's other keyframes land);
a transient I/O error is retried, bad data is not."""

import os
import subprocess
import sys
from pathlib import Path

import dagster as dg
import pyarrow as pa
import pytest

from assets.partitions import register_scene_partitions
from cm3d_pipeline.orchestration import definitions as d

from cm3d_pipeline.failures import FrameFailure
from cm3d_pipeline.labelstore import LabelStore
from cm3d_pipeline.sensors import topics
from cm3d_pipeline.sensors.reader import SceneLog
from cm3d_pipeline.storage import is_transient
from resources.sensor_logs import SensorLogStore
from cm3d_pipeline.synth.faults import corrupt_jpeg
from tests.tiny_logs import write_tiny_log

pytestmark = pytest.mark.slow  # whole DAG runs or subprocesses (pyproject: markers)

REPO_ROOT = Path(__file__).resolve().parents[2]
FRAME_ASSETS = ("camera_detections", "camera_masks", "lidar_sweeps", "frame_cuboids", "nms_cuboids", "bev_boxes",
                "fused_pseudo_labels")


def _label(tmp_path: Path, logs: Path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "CM3D_VERBOSE"}
    env.update(DAGSTER_HOME=str(tmp_path / "dagster"), CM3D_HOME=str(tmp_path), PYTHONPATH=str(REPO_ROOT))
    cmd = [sys.executable, "-m", "cm3d_pipeline.commands.cli", "label", "--logs", str(logs), "--labels", str(tmp_path / "labels"),
           "--detector", "oracle", "--segmenter", "box"]
    return subprocess.run(cmd, cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=600)


DAMAGED_SCENES = {"nan_sweep": "tiny-nan", "corrupt_jpeg": "tiny-jpeg"}


@pytest.fixture(scope="module")
def damaged(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Two 3-keyframe tiny logs whose keyframe 1 has a NaN sweep or an undecodable image, labelled by one `cm3d label`."""
    root = tmp_path_factory.mktemp("damaged")
    logs = root / "logs"
    logs.mkdir()
    # 2 sweeps per keyframe: sweep 2 is keyframe 1's, and keyframe 2's past sweep
    write_tiny_log(logs / "tiny-nan.mcap", scene="tiny-nan", num_keyframes=3, nan_at_sweep=2)
    good = write_tiny_log(root / "tiny-jpeg.mcap", scene="tiny-jpeg", num_keyframes=3)
    corrupt_jpeg(good, logs / "tiny-jpeg.mcap", image=1)
    return {"root": root, "logs": logs, "done": _label(root, logs)}


@pytest.mark.parametrize("damage", ["nan_sweep", "corrupt_jpeg"])
def test_a_damaged_keyframe_fails_alone_and_its_neighbours_land(damaged: dict, damage: str) -> None:
    scene, done = DAMAGED_SCENES[damage], damaged["done"]
    topic = topics.LIDAR if damage == "nan_sweep" else topics.image_topic("CAM_FRONT")
    with SceneLog(damaged["logs"] / f"{scene}.mcap") as log:
        t = log.info.keyframes[1].lidar_timestamp_ns if damage == "nan_sweep" else log.info.keyframes[1].camera_timestamps_ns["CAM_FRONT"]
    assert done.returncode == 1, done.stdout + done.stderr
    failed_lines = [line for line in done.stdout.splitlines() if "FAILED alone" in line and f"scene {scene}," in line]
    assert len(failed_lines) == 1 and "keyframe 001" in failed_lines[0], done.stdout
    assert f"topic {topic}" in failed_lines[0] and f"timestamp {t} ns" in failed_lines[0], failed_lines
    assert f"scene {scene}: 2 keyframes" in done.stdout, done.stdout
    assert "2 keyframes failed alone" in done.stderr  # one per log

    store = LabelStore(damaged["root"] / "labels")
    lidar_stages = ("lidar_sweeps", "bev_boxes")  # they never read images: a bad image costs them nothing
    for asset in FRAME_ASSETS:
        values = dict(store.iter_frames(asset, scene))
        assert sorted(values) == ["000", "001", "002"], asset
        failure = values["001"]
        if damage == "corrupt_jpeg" and asset in lidar_stages:
            assert not isinstance(failure, FrameFailure), asset
            continue
        assert isinstance(failure, FrameFailure), (asset, failure)
        assert failure.topic == topic and failure.timestamp_ns == t and failure.file.endswith(f"{scene}.mcap")
        assert not any(isinstance(values[k], FrameFailure) for k in ("000", "002")), asset
    # the neighbours have their labels, the sweeps of keyframe 2 leave out the damaged one
    labels = dict(store.iter_frames("fused_pseudo_labels", scene))
    assert all(isinstance(labels[k], pa.Table) for k in ("000", "002"))
    sweeps = dict(store.iter_frames("lidar_sweeps", scene))
    assert len(sweeps["002"]) > 0
    evaluation = store.read("pseudo_label_eval", scene)
    assert list(evaluation["frames_failed_alone"]) == ["001"]
    export = store.read("scene_export", scene)
    assert list(export["frames_failed_alone"]) == ["001"]


def test_frame_failures_round_trip_through_the_label_store(tmp_path: Path) -> None:
    store = LabelStore(tmp_path)
    failure = FrameFailure("lidar_sweeps", "file x.mcap, topic /LIDAR_TOP, timestamp 5 ns: 1 of 9 points are NaN", "x.mcap", "/LIDAR_TOP", 5)
    store.write("lidar_sweeps", pa.table({"a": [1]}), scene="s", frame="003")
    store.write("lidar_sweeps", failure, scene="s", frame="003")  # replaces the earlier value
    assert store.read("lidar_sweeps", "s", "003") == failure
    store.write("other", {"stage": "x", "error": "y"}, scene="s")  # an ordinary dict stays a dict
    assert store.read("other", "s") == {"stage": "x", "error": "y"}


def _flaky_open(monkeypatch: pytest.MonkeyPatch, error: Exception, times: int) -> list[int]:
    """Make SensorLogStore.open raise `error` its first `times` calls; returns the call counter."""
    calls = [0]
    real = SensorLogStore.open

    def flaky(self: SensorLogStore, scene: str):
        calls[0] += 1
        if calls[0] <= times:
            raise error
        return real(self, scene)

    monkeypatch.setattr(SensorLogStore, "open", flaky)
    return calls


@pytest.mark.parametrize("error, retried", [(ConnectionResetError("connection reset by peer"), True),
                                            (FileNotFoundError("no such log"), False)])
def test_transient_io_errors_are_retried_and_permanent_ones_not(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                error: Exception, retried: bool) -> None:
    write_tiny_log(tmp_path / "logs" / "tiny-0000.mcap", num_keyframes=1)
    calls = _flaky_open(monkeypatch, error, times=1)
    resources = d.build_resources(log_dir=str(tmp_path / "logs"), label_root=str(tmp_path / "labels"))
    with dg.DagsterInstance.ephemeral() as instance:
        register_scene_partitions(instance, {"tiny-0000": 1})
        if retried:
            result = dg.materialize(d.SCENE_ASSETS, instance=instance, resources=resources, partition_key="tiny-0000")
            assert result.success and calls[0] == 2
        else:
            with pytest.raises(FileNotFoundError, match="no such log"):
                dg.materialize(d.SCENE_ASSETS, instance=instance, resources=resources, partition_key="tiny-0000")
            assert calls[0] == 1
    assert is_transient(error) is retried


def test_is_transient_looks_through_wrapping_errors() -> None:
    try:
        try:
            raise TimeoutError("read timed out")
        except TimeoutError as inner:
            raise ValueError("cannot read x.parquet") from inner
    except ValueError as exc:
        assert is_transient(exc)
    assert not is_transient(ValueError("bad value")) and not is_transient(PermissionError("denied"))
