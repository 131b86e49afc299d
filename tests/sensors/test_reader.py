"""Sensor-log round trips and the reader's validation of bad input."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from cm3d_pipeline.errors import Cm3dError, SensorLogError
from cm3d_pipeline.sensors import SceneLog, topics
from tests.tiny_logs import START_NS, SWEEP_PERIOD_NS, copy_log_without, write_tiny_log


@pytest.fixture()
def tiny(tmp_path: Path) -> Path:
    return write_tiny_log(tmp_path / "tiny-0000.mcap", num_keyframes=3, cameras=("CAM_FRONT", "CAM_BACK"))


def test_round_trip_keyframes_sweeps_and_annotations(tiny: Path) -> None:
    with SceneLog(tiny) as log:
        assert log.info.name == "tiny-0000" and log.num_keyframes == 3
        assert log.info.cameras == ("CAM_FRONT", "CAM_BACK")
        assert [lane.kind for lane in log.lanes] == ["lane", "lane_connector"]
        np.testing.assert_allclose(log.T_ego_from_lidar[:3, 3], [0, 0, 1.8])
        kf = log.keyframe(2)
        assert kf.timestamp_ns == START_NS + 4 * SWEEP_PERIOD_NS
        assert kf.sweep.points.shape == (300, 4) and kf.sweep.points.dtype == np.float32
        np.testing.assert_array_equal(kf.sweep.ring, np.arange(300) % 32)
        np.testing.assert_allclose(kf.sweep.T_global_from_ego[:3, 3], [4, 0, 0])
        np.testing.assert_allclose(kf.ref.ego_pose, [4, 0, 0, 1, 0, 0, 0])
        assert set(kf.images) == {"CAM_FRONT", "CAM_BACK"}
        assert log.decode_image(kf.images["CAM_BACK"]).shape == (90, 160, 3)
        np.testing.assert_allclose(kf.T_global_from_ego_at_camera["CAM_FRONT"][:3, 3], [4, 0, 0])
        gt = kf.annotations.to_pylist()
        assert len(gt) == 1 and gt[0]["class"] == "car" and gt[0]["x"] == pytest.approx(14.0)
        assert gt[0]["yaw"] == pytest.approx(0.1) and gt[0]["num_points"] == 12 and gt[0]["vx"] == 2.0
        assert gt[0]["attribute"] == "vehicle.moving"


def test_sweeps_past_and_future_use_their_own_poses(tiny: Path) -> None:
    with SceneLog(tiny) as log:
        past = log.sweeps(1, 3, "past")
        assert [s.timestamp_ns for s in past] == [START_NS + k * SWEEP_PERIOD_NS for k in (2, 1, 0)]
        assert [s.T_global_from_ego[0, 3] for s in past] == [2.0, 1.0, 0.0]
        future = log.sweeps(1, 3, "future")
        assert [s.T_global_from_ego[0, 3] for s in future] == [2.0, 3.0, 4.0]
        assert len(log.sweeps(0, 5, "past")) == 1  # nothing before the first sweep


def test_annotations_alone_equal_those_of_the_full_keyframe_read(tiny: Path) -> None:
    with SceneLog(tiny) as log:
        for k in range(log.num_keyframes):
            alone, full = log.annotations(k), log.keyframe(k).annotations
            assert alone.num_rows == 1 and alone.equals(full)
            without = log.keyframe(k, annotations=False)
            assert without.annotations is None and without.images == log.keyframe(k).images
        with pytest.raises(SensorLogError, match="keyframe 3 does not exist"):
            log.annotations(3)


def test_one_camera_image_alone_equals_that_of_the_full_keyframe_read(tiny: Path) -> None:
    with SceneLog(tiny) as log:
        for k in range(log.num_keyframes):
            for cam in ("CAM_FRONT", "CAM_BACK"):
                assert log.camera_image(k, cam) == log.keyframe(k).images[cam]
        with pytest.raises(SensorLogError, match="keyframe 0 has no image from CAM_LEFT"):
            log.camera_image(0, "CAM_LEFT")
        with pytest.raises(SensorLogError, match="keyframe 3 does not exist"):
            log.camera_image(3, "CAM_FRONT")


def test_keyframe_out_of_range_names_the_file(tiny: Path) -> None:
    with SceneLog(tiny) as log, pytest.raises(SensorLogError, match="keyframe 3 does not exist"):
        log.keyframe(3)


def test_writer_failure_leaves_no_file(tmp_path: Path) -> None:
    target = tmp_path / "broken.mcap"
    with pytest.raises(RuntimeError):
        from cm3d_pipeline.sensors import SceneLogWriter
        from tests.tiny_logs import tiny_camera
        with SceneLogWriter(target, scene_name="broken", dataset="t", cameras=[tiny_camera()], T_ego_from_lidar=np.eye(4)) as w:
            w.write_sweep(START_NS, np.zeros((5, 4)), np.eye(4))
            raise RuntimeError("importer crashed")
    assert os.listdir(tmp_path) == []


def test_writer_refuses_keyframe_without_sweep(tmp_path: Path) -> None:
    from cm3d_pipeline.sensors import SceneLogWriter
    from tests.tiny_logs import tiny_camera
    with pytest.raises(Cm3dError, match="no LiDAR sweep"):
        with SceneLogWriter(tmp_path / "x.mcap", scene_name="x", dataset="t", cameras=[tiny_camera()], T_ego_from_lidar=np.eye(4)) as w:
            w.write_sweep(START_NS, np.zeros((5, 4)), np.eye(4))
            w.add_keyframe("k", START_NS + 1, {"CAM_FRONT": None})
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("fraction", [0.0, 0.01, 0.3, 0.6, 0.95, 0.999])
def test_truncated_log_is_reported(tiny: Path, tmp_path: Path, fraction: float) -> None:
    data = tiny.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * fraction)])
    with pytest.raises(SensorLogError, match=r"cut\.mcap.*(truncated|too short)"):
        SceneLog(cut)


def test_corrupt_first_chunk_fails_at_open(tiny: Path, tmp_path: Path) -> None:
    data = bytearray(tiny.read_bytes())
    with SceneLog(tiny) as log:
        chunk = log._summary.chunk_indexes[0]
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[middle:middle + 64] = bytes(64)
    bad = tmp_path / "bad0.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(SensorLogError, match=r"bad0\.mcap, timestamp \d+ ns: corrupt data while reading /tf"):
        SceneLog(bad)


def test_corrupt_chunk_names_topic_window(tmp_path: Path) -> None:
    tiny = write_tiny_log(tmp_path / "chunked.mcap", num_keyframes=3, chunk_size=8 << 10)
    data = bytearray(tiny.read_bytes())
    with SceneLog(tiny) as log:
        assert len(log._summary.chunk_indexes) > 3
        chunk = log._summary.chunk_indexes[-1]
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[middle:middle + 64] = bytes(64)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with SceneLog(bad) as log, pytest.raises(SensorLogError, match=r"bad\.mcap.*corrupt data while reading.*/LIDAR_TOP"):
        for i in range(log.num_keyframes):
            log.keyframe(i)


def test_bad_jpeg_is_reported_with_topic_and_timestamp(tmp_path: Path) -> None:
    path = write_tiny_log(tmp_path / "jpeg.mcap", image_bytes=b"\xff\xd8\xff not really a jpeg")
    with SceneLog(path) as log:
        kf = log.keyframe(1)
        with pytest.raises(SensorLogError, match=rf"jpeg\.mcap, topic /CAM_FRONT/image, timestamp {kf.images['CAM_FRONT'].timestamp_ns} ns: image.*cannot be decoded"):
            log.decode_image(kf.images["CAM_FRONT"])


def test_nan_points_are_reported(tmp_path: Path) -> None:
    path = write_tiny_log(tmp_path / "nan.mcap", nan_at_sweep=2)
    with SceneLog(path) as log:
        log.keyframe(0)
        with pytest.raises(SensorLogError, match=rf"topic /LIDAR_TOP, timestamp {START_NS + 2 * SWEEP_PERIOD_NS} ns: 1 of 300 points are NaN"):
            log.keyframe(1)


@pytest.mark.parametrize("topic", [topics.LIDAR, topics.TF, "/CAM_FRONT/camera_info", "/CAM_FRONT/image", topics.ANNOTATIONS, topics.LANES])
def test_dropped_topic_is_reported(tiny: Path, tmp_path: Path, topic: str) -> None:
    dropped = copy_log_without(tiny, tmp_path / "dropped.mcap", topic=topic)
    with pytest.raises(SensorLogError, match=rf"dropped\.mcap, topic {topic}: required topic is missing"):
        SceneLog(dropped)


def test_dropped_metadata_is_reported(tiny: Path, tmp_path: Path) -> None:
    dropped = copy_log_without(tiny, tmp_path / "nometa.mcap", metadata="keyframes")
    with pytest.raises(SensorLogError, match="metadata record 'keyframes' is missing"):
        SceneLog(dropped)


def test_copy_without_nothing_reads_back_identically(tiny: Path, tmp_path: Path) -> None:
    copy = copy_log_without(tiny, tmp_path / "copy.mcap")
    with SceneLog(tiny) as a, SceneLog(copy) as b:
        np.testing.assert_array_equal(a.keyframe(1).sweep.points, b.keyframe(1).sweep.points)


def test_not_an_mcap_file(tmp_path: Path) -> None:
    path = tmp_path / "notes.mcap"
    path.write_bytes(b"hello world, this is not a log at all" * 4)
    with pytest.raises(SensorLogError, match="not an MCAP file"):
        SceneLog(path)
    with pytest.raises(SensorLogError, match="no such sensor log"):
        SceneLog(tmp_path / "absent.mcap")
