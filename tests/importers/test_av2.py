"""`cm3d import av2` on the real Argoverse 2 log snippet (2 sweeps, 9 calibrated cameras, map).

Measured when this test was written: counted in the LiDAR (= ego) frame, where AV2 cuboids
stand upright, 145 of the 146 boxes of the 2 keyframes hold exactly their num_interior_pts and
one differs by 1 (a point on a face). Counted upright in the global (city) frame instead, only
85-90 % are within 2 points (worst +105): the ego is tilted by ~2.6 degrees on this hill and
BOX_SCHEMA boxes carry yaw only.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pyarrow.feather as feather
import pytest

from cm3d_pipeline.errors import DatasetError
from cm3d_pipeline.importers.av2 import import_av2
from cm3d_pipeline.sensors import SceneLog
from tests.importers.roundtrip import agreement, box_arrays, point_counts

LOG_ID = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
SWEEPS = (315966265259836000, 315966265360032000)
VEHICLES = {"car", "truck", "bus", "trailer"}


@pytest.fixture(scope="module")
def log_dir(av2_log_dir: Path) -> Path:
    return av2_log_dir / "val" / LOG_ID


@pytest.fixture(scope="module")
def imported(av2_log_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("av2")
    (result,) = import_av2(av2_log_dir, out)  # the dataset folder: finds val/<log_id>
    assert result.path == out / f"{LOG_ID}.mcap"
    assert (result.keyframes, result.sweeps, result.images) == (2, 2, 0)
    assert result.dropped == {"BOLLARD": 14, "STROLLER": 2}
    return result.path


def test_points_in_boxes_match_num_interior_pts(imported: Path, log_dir: Path) -> None:
    ann = feather.read_table(log_dir / "annotations.feather").to_pandas()
    with SceneLog(imported) as log:
        assert log.info.dataset == "av2" and log.info.has_annotations
        np.testing.assert_array_equal(log.T_ego_from_lidar, np.eye(4))
        for index, t in enumerate(SWEEPS):
            frame = log.keyframe(index)
            assert frame.timestamp_ns == t
            rows = ann[(ann.timestamp_ns == t) & ~ann.category.isin(["BOLLARD", "STROLLER"])]
            assert frame.annotations.num_rows == len(rows) == 73
            assert frame.annotations.column("track_id").to_pylist() == rows.track_uuid.tolist()
            expected = rows.num_interior_pts.to_numpy()
            fraction, worst, box = agreement(point_counts(frame, upright_in="lidar"), expected)
            print(f"av2 keyframe {index}: {fraction:.1%} of {len(expected)} boxes within 2 points, worst diff {worst} (box {box})")
            assert fraction >= 0.95 and abs(worst) <= 2


def test_sweep_and_pose_are_stored_as_given(imported: Path, log_dir: Path) -> None:
    lidar = feather.read_table(log_dir / "sensors" / "lidar" / f"{SWEEPS[1]}.feather").to_pandas()
    poses = feather.read_table(log_dir / "city_SE3_egovehicle.feather").to_pandas().set_index("timestamp_ns")
    with SceneLog(imported) as log:
        (sweep,) = log.sweeps(1, 1)
    np.testing.assert_array_equal(sweep.points[:, :3], lidar[["x", "y", "z"]].to_numpy().astype(np.float32))
    np.testing.assert_array_equal(sweep.points[:, 3], lidar.intensity.to_numpy().astype(np.float32))
    np.testing.assert_array_equal(sweep.ring, lidar.laser_number.to_numpy().astype(np.float32))
    np.testing.assert_allclose(sweep.T_global_from_ego[:3, 3], poses.loc[SWEEPS[1], ["tx_m", "ty_m", "tz_m"]], atol=1e-9)


def test_boxes_have_classes_velocities_and_attributes(imported: Path) -> None:
    with SceneLog(imported) as log:
        ann = log.keyframe(0).annotations.to_pydict()
    assert set(ann["class"]) == {"car", "pedestrian", "bicycle", "motorcycle", "truck", "traffic_cone", "trailer"}
    speed = np.hypot(ann["vx"], ann["vy"])
    assert np.isfinite(speed).all()  # every track is seen at several annotated times
    moving = [a for a, c, s in zip(ann["attribute"], ann["class"], speed) if c == "car" and s > 0.5]
    assert moving and set(moving) == {"vehicle.moving"}
    assert {a for a, c in zip(ann["attribute"], ann["class"]) if c == "traffic_cone"} == {""}


def test_lanes_follow_travel_and_vehicle_headings(imported: Path, log_dir: Path) -> None:
    archive = json.loads(next((log_dir / "map").glob("log_map_archive_*.json")).read_text())
    segments = {str(k): v for k, v in archive["lane_segments"].items() if v["lane_type"] != "BIKE"}
    with SceneLog(imported) as log:
        lanes = {lane.lane_id: lane for lane in log.lanes}
        frame = log.keyframe(0)
    assert set(lanes) == set(segments)
    assert {k for k, lane in lanes.items() if lane.kind == "lane_connector"} == {
        k for k, v in segments.items() if v["is_intersection"]}
    gaps = [np.linalg.norm(lanes[k].points_xyz[-1] - lanes[str(s)].points_xyz[0])
            for k, v in segments.items() for s in v["successors"] if str(s) in lanes]
    assert len(gaps) > 100 and np.quantile(gaps, 0.95) < 0.1  # each lane ends where its successors begin
    # GT vehicle headings agree (mod 180 degrees) with the nearest lane direction.
    pts = np.concatenate([lane.points_xyz for lane in lanes.values()])
    yaw = np.concatenate([_directions(lane.points_xyz) for lane in lanes.values()])
    centre, _lwh, box_yaw = box_arrays(frame)
    ann = frame.annotations.to_pydict()
    heading_diffs, travel_diffs = [], []
    for c, p, y, vx, vy in zip(ann["class"], centre, box_yaw, ann["vx"], ann["vy"]):
        d = np.linalg.norm(pts[:, :2] - p[:2], axis=1)
        j = int(np.argmin(d))
        if c in VEHICLES and d[j] < 2.0:
            heading_diffs.append(abs((y - yaw[j] + math.pi / 2) % math.pi - math.pi / 2))
            if math.hypot(vx, vy) > 2.0:  # moving vehicles drive along the lane, not against it
                travel_diffs.append(abs(np.angle(np.exp(1j * (math.atan2(vy, vx) - yaw[j])))))
    # Measured when written: 28 of 30 within 15 degrees; 14 of 15 moving ones within 10 degrees.
    assert len(heading_diffs) >= 20 and np.mean(np.degrees(heading_diffs) < 15) >= 0.8
    assert len(travel_diffs) >= 10 and np.mean(np.degrees(travel_diffs) < 30) >= 0.8


def _directions(points: np.ndarray) -> np.ndarray:
    d = np.diff(points[:, :2], axis=0)
    yaw = np.arctan2(d[:, 1], d[:, 0])
    return np.r_[yaw, yaw[-1]]


def _link_log(log_dir: Path, dst: Path, skip: tuple[str, ...] = ()) -> Path:
    dst.mkdir(parents=True)
    for path in log_dir.iterdir():
        if path.name not in skip:
            (dst / path.name).symlink_to(path)
    return dst


def test_camera_images_are_imported_when_present(log_dir: Path, tmp_path: Path) -> None:
    fake = _link_log(log_dir, tmp_path / "val" / LOG_ID, skip=("sensors",))
    (fake / "sensors").mkdir()
    (fake / "sensors" / "lidar").symlink_to(log_dir / "sensors" / "lidar")
    poses = feather.read_table(log_dir / "city_SE3_egovehicle.feather").column("timestamp_ns").to_numpy()
    t_img = int(poses[np.argmin(np.abs(poses - (SWEEPS[0] + 20_000_000)))])  # a pose time ~20 ms after sweep 0
    cam_dir = fake / "sensors" / "cameras" / "ring_front_center"
    cam_dir.mkdir(parents=True)
    image = cv2.imencode(".jpg", np.full((2048, 1550, 3), 128, np.uint8))[1].tobytes()
    (cam_dir / f"{t_img}.jpg").write_bytes(image)
    (cam_dir / f"{SWEEPS[0] - 400_000_000}.jpg").write_bytes(image)  # too far from any keyframe
    (result,) = import_av2(tmp_path / "val", tmp_path / "out", keyframe_every=2)
    assert (result.keyframes, result.sweeps, result.images) == (1, 2, 1)
    with SceneLog(result.path) as log:
        frame = log.keyframe(0)
        assert frame.ref.camera_timestamps_ns["CAM_RING_FRONT_CENTER"] == t_img
        assert frame.ref.camera_timestamps_ns["CAM_RING_FRONT_LEFT"] is None
        assert log.decode_image(frame.images["CAM_RING_FRONT_CENTER"]).shape == (2048, 1550, 3)
        pose_row = feather.read_table(log_dir / "city_SE3_egovehicle.feather").to_pandas().set_index("timestamp_ns").loc[t_img]
        np.testing.assert_allclose(frame.T_global_from_ego_at_camera["CAM_RING_FRONT_CENTER"][:3, 3],
                                   pose_row[["tx_m", "ty_m", "tz_m"]].to_numpy(dtype=float), atol=1e-9)
        cam = log.cameras["CAM_RING_FRONT_CENTER"]
        assert (cam.width, cam.height) == (1550, 2048) and cam.distortion_model == "plumb_bob"
        # The camera looks forward: its optical axis (z) is the ego +x axis.
        np.testing.assert_allclose(cam.T_ego_from_camera[:3, 2], [1, 0, 0], atol=0.02)


def test_missing_pose_table_fails_without_output(log_dir: Path, tmp_path: Path) -> None:
    fake = _link_log(log_dir, tmp_path / LOG_ID, skip=("city_SE3_egovehicle.feather",))
    out = tmp_path / "out"
    with pytest.raises(DatasetError, match=r"city_SE3_egovehicle\.feather: required Argoverse 2 file is missing"):
        import_av2(fake, out)
    with pytest.raises(DatasetError, match="no Argoverse 2 log directories"):
        import_av2(log_dir / "map", out)
    assert not out.exists() or not any(out.iterdir())


def test_log_without_calibration_imports_lidar_only_with_one_warning(log_dir: Path, tmp_path: Path,
                                                                     caplog: pytest.LogCaptureFixture) -> None:
    fake = _link_log(log_dir, tmp_path / LOG_ID, skip=("calibration",))
    with caplog.at_level("WARNING"):
        (result,) = import_av2(fake, tmp_path / "out")
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warnings) == 1 and "no calibration/ folder" in warnings[0] and "LiDAR-only" in warnings[0], warnings
    assert (result.keyframes, result.sweeps, result.images, result.boxes) == (2, 2, 0, 146)
    with SceneLog(result.path) as log:
        assert log.info.cameras == () and log.cameras == {} and log.info.has_annotations and log.info.has_map
        frame = log.keyframe(1)
        assert frame.images == {} and len(frame.sweep.points) > 10_000 and frame.annotations.num_rows > 0


def test_a_sweep_in_another_declared_layout_reads_the_same_points_and_a_wrong_one_is_refused(log_dir: Path,
                                                                                             tmp_path: Path) -> None:
    import pyarrow as pa

    (original,) = import_av2(log_dir, tmp_path / "original")
    fake = _link_log(log_dir, tmp_path / "relaid" / LOG_ID, skip=("sensors",))
    (fake / "sensors" / "lidar").mkdir(parents=True)
    for path in sorted((log_dir / "sensors" / "lidar").iterdir()):
        table = feather.read_table(path)  # float32 columns in reverse order, plus a column AV2 does not have
        relaid = pa.table({name: table.column(name).cast(pa.float32()) if name in ("x", "y", "z") else table.column(name)
                           for name in reversed(table.column_names)}).append_column("extra", pa.array(np.zeros(table.num_rows)))
        feather.write_feather(relaid, fake / "sensors" / "lidar" / path.name)
    (relaid_result,) = import_av2(fake, tmp_path / "relaid_out")
    with SceneLog(original.path) as a, SceneLog(relaid_result.path) as b:
        np.testing.assert_array_equal(a.keyframe(1).sweep.points, b.keyframe(1).sweep.points)
    sweep = sorted((fake / "sensors" / "lidar").iterdir())[0]
    table = feather.read_table(sweep)
    as_millimetres = table.set_column(table.schema.get_field_index("x"), "x", pa.compute.multiply(table.column("x"), 1000.0))
    feather.write_feather(as_millimetres, sweep)
    with pytest.raises(DatasetError, match=rf"{sweep.name}: .* points are implausible"):
        import_av2(fake, tmp_path / "mm_out")
    feather.write_feather(table.set_column(table.schema.get_field_index("z"), "z", pa.array(["1.0"] * table.num_rows)), sweep)
    with pytest.raises(DatasetError, match=rf"{sweep.name}: columns z \(string\) are not numeric"):
        import_av2(fake, tmp_path / "str_out")
    assert not (tmp_path / "mm_out").exists() or not any((tmp_path / "mm_out").iterdir())


def test_log_without_annotations_gets_unannotated_keyframes(log_dir: Path, tmp_path: Path) -> None:
    fake = _link_log(log_dir, tmp_path / LOG_ID, skip=("annotations.feather",))
    (result,) = import_av2(fake, tmp_path / "out")
    assert (result.keyframes, result.sweeps, result.boxes) == (2, 2, 0)
    with SceneLog(result.path) as log:
        assert not log.info.has_annotations and log.info.has_map
        assert log.keyframe(1).annotations is None
