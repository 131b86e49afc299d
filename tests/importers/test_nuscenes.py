"""`cm3d import nuscenes` on a tiny dataroot the test writes, whole and as extracts come; the devkit as reference."""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

import numpy as np
import pytest

from cm3d_pipeline.errors import DatasetError, SensorLogError
from cm3d_pipeline.geometry import invert_transform, transform_points
from cm3d_pipeline.importers._nuscenes_tables import DETECTION_NAMES, NuScenesTables
from cm3d_pipeline.importers.nuscenes import import_nuscenes
from cm3d_pipeline.sensors import SceneLog
from tests.importers import tiny_nuscenes as tn
from tests.importers.roundtrip import pinhole, point_counts, project_through_log



def _devkit():
    return pytest.importorskip("nuscenes.nuscenes", reason="nuscenes-devkit is not installed (the reference)")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tn.TinyNuScenes:
    return tn.write_tiny_nuscenes(tmp_path_factory.mktemp("tiny_nuscenes"))


@pytest.fixture(scope="module")
def imported(tiny: tn.TinyNuScenes, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("tiny_nuscenes_logs")
    results = import_nuscenes(tiny.dataroot, out, version=tn.VERSION)
    assert [r.scene for r in results] == ["scene-0001", "scene-0002"]
    assert [(r.keyframes, r.sweeps, r.images, r.boxes) for r in results] == [(3, 21, 18, 6), (2, 11, 12, 0)]
    assert results[0].dropped == {"animal": 1}
    return {r.scene: r.path for r in results}


def test_keyframes_are_samples_and_all_sweeps_are_kept(imported: dict[str, Path], tiny: tn.TinyNuScenes) -> None:
    with SceneLog(imported["scene-0001"]) as log:
        assert log.info.dataset == "nuscenes" and log.info.description.startswith("tiny scene-0001 (nuScenes v1.0-mini at")
        assert [kf.token for kf in log.info.keyframes] == tiny.sample_tokens["scene-0001"]
        assert list(log.info.sweep_timestamps_ns) == tiny.lidar_times_ns["scene-0001"]
        assert [kf.lidar_timestamp_ns for kf in log.info.keyframes] == tiny.lidar_times_ns["scene-0001"][::10]
        np.testing.assert_allclose(log.T_ego_from_lidar, tn.T_EGO_FROM_LIDAR, atol=1e-12)
        sweeps = log.sweeps(2, 21, "past")
    assert len(sweeps) == 21
    for sweep in sweeps:  # each sweep keeps the ego pose at its own timestamp
        np.testing.assert_allclose(sweep.T_global_from_ego, tiny.ego_poses[sweep.timestamp_ns], atol=1e-9)
    with SceneLog(imported["scene-0002"]) as log:
        assert list(log.info.sweep_timestamps_ns) == tiny.lidar_times_ns["scene-0002"]


def test_boxes_hold_their_points_with_devkit_velocities(imported: dict[str, Path]) -> None:
    with SceneLog(imported["scene-0001"]) as log:
        for index in range(3):
            frame = log.keyframe(index)
            ann = frame.annotations.to_pydict()
            assert ann["class"] == ["car", "pedestrian"]
            assert ann["track_id"] == ["inst-car", "inst-ped"]
            assert ann["num_points"] == [tn.POINTS_PER_BOX["car"], tn.POINTS_PER_BOX["ped"]]
            np.testing.assert_array_equal(point_counts(frame, upright_in="global"), ann["num_points"])
            np.testing.assert_allclose(ann["length"], [4.5, 0.7])  # nuScenes size is [w, l, h]
            np.testing.assert_allclose(ann["width"], [1.9, 0.6])
            np.testing.assert_allclose(ann["yaw"], [0.0, 1.0], atol=1e-12)
            np.testing.assert_allclose(ann["vx"], [tn.CAR_SPEED, 0.0], atol=1e-9)
            np.testing.assert_allclose(ann["vy"], [0.0, 0.0], atol=1e-9)
            assert ann["attribute"] == ["vehicle.moving", "pedestrian.standing"]


def test_cameras_project_like_the_dataset_calibration(imported: dict[str, Path], tiny: tn.TinyNuScenes) -> None:
    with SceneLog(imported["scene-0001"]) as log:
        frame = log.keyframe(1)
        assert log.info.cameras == tuple(sorted(tn.CAMERAS))
        car_global = np.array([tn.boxes_at(frame.timestamp_ns // 1000)["car"][0]])
        T_lidar_from_global = invert_transform(tiny.ego_poses[frame.timestamp_ns] @ tn.T_EGO_FROM_LIDAR)
        car_lidar = transform_points(T_lidar_from_global, car_global)
        for i, cam in enumerate(tn.CAMERAS):
            t_cam = frame.ref.camera_timestamps_ns[cam]
            assert log.decode_image(frame.images[cam]).shape == (tn.IMAGE_H, tn.IMAGE_W, 3)
            T_cam_from_global = invert_transform(tiny.ego_poses[t_cam] @ tn.camera_extrinsic(i))
            expected = pinhole(np.array(tn.K), transform_points(T_cam_from_global, car_global))
            np.testing.assert_allclose(project_through_log(frame, cam, car_lidar), expected, atol=1e-6)


def test_lanes_from_the_map_expansion(imported: dict[str, Path]) -> None:
    _devkit()  # lanes are discretised with the devkit's arcline code
    with SceneLog(imported["scene-0001"]) as log:
        lanes = {lane.lane_id: lane for lane in log.lanes}
    assert {k: v.kind for k, v in lanes.items()} == {"lane-1": "lane", "conn-1": "lane_connector"}  # lane-far cropped
    lane, conn = lanes["lane-1"].points_xyz, lanes["conn-1"].points_xyz
    np.testing.assert_allclose(lane[0, :2], tn.LANE_START[:2], atol=1e-9)
    assert np.linalg.norm(lane[-1, :2] - lane[0, :2]) == pytest.approx(tn.LANE_LENGTH, abs=1e-6)
    np.testing.assert_allclose(conn[0], lane[-1], atol=1e-6)  # ordered along travel, connected
    steps = np.linalg.norm(np.diff(lane[:, :2], axis=0), axis=1)
    assert steps.min() > 0.1 and steps.max() <= 0.5 + 1e-9
    end_dir = conn[-1, :2] - conn[-2, :2]
    assert np.arctan2(end_dir[1], end_dir[0]) == pytest.approx(tn.EGO_YAW + np.pi / 2, abs=0.05)  # left turn
    with SceneLog(imported["scene-0002"]) as log:
        assert not log.info.has_map  # 300 m further on: no lane within the margin


def test_scene_selection_and_no_map(tiny: tn.TinyNuScenes, tmp_path: Path) -> None:
    (result,) = import_nuscenes(tiny.dataroot, tmp_path, version=tn.VERSION, scenes=["scene-0002"], with_map=False)
    assert result.scene == "scene-0002" and [p.name for p in tmp_path.iterdir()] == ["scene-0002.mcap"]
    with SceneLog(result.path) as log:
        assert log.info.has_annotations and not log.info.has_map
        assert log.keyframe(1).annotations.num_rows == 0
    with pytest.raises(DatasetError, match=r"scene\.json: no scenes named \['scene-9999'\]"):
        import_nuscenes(tiny.dataroot, tmp_path, version=tn.VERSION, scenes=["scene-9999"])


def test_missing_table_or_keyframe_lidar_file_fails_without_output(tmp_path: Path) -> None:
    tiny = tn.write_tiny_nuscenes(tmp_path / "root", with_map=False)
    out = tmp_path / "out"
    keyframe_lidar = tiny.lidar_files[10]  # sample 1 of scene-0001
    keyframe_lidar.unlink()
    with pytest.raises(DatasetError, match=rf"{keyframe_lidar.name}: file listed in .*sample_data\.json is missing"):
        import_nuscenes(tiny.dataroot, out, version=tn.VERSION)
    (tiny.dataroot / tn.VERSION / "instance.json").unlink()  # annotations without their instances
    with pytest.raises(DatasetError, match=r"instance\.json: required nuScenes table is missing"):
        import_nuscenes(tiny.dataroot, out, version=tn.VERSION)
    (tiny.dataroot / tn.VERSION / "sensor.json").unlink()
    with pytest.raises(DatasetError, match=r"sensor\.json: required nuScenes table is missing"):
        import_nuscenes(tiny.dataroot, out, version=tn.VERSION)
    with pytest.raises(DatasetError, match="no such nuScenes table folder"):
        import_nuscenes(tiny.dataroot, out, version="v1.0-trainval")
    assert not out.exists() or not any(out.iterdir())


def test_an_unlabelled_drive_without_annotation_tables_imports_without_ground_truth(
        imported: dict[str, Path], tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """A drive exported in the nuScenes layout before anyone labelled it has no sample_annotation,
    instance or category table: its logs equal the labelled import's, less the annotations."""
    tiny = tn.write_tiny_nuscenes(tmp_path / "root", with_map=False)
    for table in ("sample_annotation", "instance", "category"):
        (tiny.dataroot / tn.VERSION / f"{table}.json").unlink()
    with caplog.at_level(logging.WARNING):
        results = import_nuscenes(tiny.dataroot, tmp_path / "out", version=tn.VERSION)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert sum("no sample_annotation.json: an unlabelled drive" in w for w in warnings) == 1, warnings
    assert [(r.keyframes, r.images, r.boxes) for r in results] == [(3, 18, 0), (2, 12, 0)]
    for scene in ("scene-0001", "scene-0002"):
        with SceneLog(imported[scene]) as full, SceneLog(tmp_path / "out" / f"{scene}.mcap") as bare:
            assert not bare.info.has_annotations
            assert [kf.token for kf in bare.info.keyframes] == [kf.token for kf in full.info.keyframes]
            for index in range(full.num_keyframes):
                a, b = full.keyframe(index), bare.keyframe(index)
                np.testing.assert_array_equal(a.sweep.points, b.sweep.points)
                assert b.annotations is None


def test_another_rigs_lidar_is_read_from_the_sensor_table(imported: dict[str, Path], tmp_path: Path) -> None:
    """A rig whose LiDAR is not called LIDAR_TOP imports the same points; with several lidars and no
    LIDAR_TOP the import asks for --lidar, naming them, and `lidar=` picks one."""
    tiny = tn.write_tiny_nuscenes(tmp_path / "root", with_map=False)
    sensor_json = tiny.dataroot / tn.VERSION / "sensor.json"
    sensors = json.loads(sensor_json.read_text())
    for row in sensors:
        if row["channel"] == "LIDAR_TOP":
            row["channel"] = "LIDAR_ROOF"
    sensor_json.write_text(json.dumps(sensors))
    (result, _) = import_nuscenes(tiny.dataroot, tmp_path / "out", version=tn.VERSION)
    with SceneLog(imported["scene-0001"]) as full, SceneLog(result.path) as other:
        assert other.info.sweep_timestamps_ns == full.info.sweep_timestamps_ns
        np.testing.assert_array_equal(other.keyframe(1).sweep.points, full.keyframe(1).sweep.points)
    sensor_json.write_text(json.dumps(sensors + [{"token": "sensor-rear", "channel": "LIDAR_REAR", "modality": "lidar"}]))
    with pytest.raises(DatasetError, match=r"sensor\.json: cannot tell which LiDAR to read \(several lidar channels "
                                           r"\['LIDAR_REAR', 'LIDAR_ROOF'\]: pick one with --lidar\)"):
        import_nuscenes(tiny.dataroot, tmp_path / "out2", version=tn.VERSION)
    with pytest.raises(DatasetError, match=r"no lidar channel 'LIDAR_X'"):
        import_nuscenes(tiny.dataroot, tmp_path / "out2", version=tn.VERSION, lidar="LIDAR_X")
    (picked, _) = import_nuscenes(tiny.dataroot, tmp_path / "out2", version=tn.VERSION, lidar="LIDAR_ROOF")
    assert picked.sweeps == result.sweeps


def _make_extract(tiny: tn.TinyNuScenes, version: str) -> int:
    """Turn the tiny dataroot into an extract as they come: tables in `version`/, no attribute,
    visibility, log or map table, no sweep files (keyframe LiDAR only). Returns the sweeps removed."""
    (tiny.dataroot / tn.VERSION).rename(tiny.dataroot / version)
    for table in ("attribute", "visibility", "log", "map"):
        (tiny.dataroot / version / f"{table}.json").unlink()
    removed = 0
    for path in tiny.lidar_files:
        if "/sweeps/" in path.as_posix():
            path.unlink()
            removed += 1
    return removed


def test_an_extract_as_it_comes_imports_with_one_warning_per_missing_part(
        imported: dict[str, Path], tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    tiny = tn.write_tiny_nuscenes(tmp_path / "root", with_map=True)
    removed = _make_extract(tiny, "v1.0-mini-extract")
    with caplog.at_level(logging.WARNING):
        results = import_nuscenes(tiny.dataroot, tmp_path / "out")  # the only table folder is found
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    for table in ("attribute", "visibility", "log", "map"):
        assert sum(f"optional nuScenes table {table}.json is missing" in w for w in warnings) == 1, warnings
    assert sum("sweep files listed in" in w for w in warnings) == 2  # one per scene
    assert any(f"scene scene-0001: {removed - 9} of 21 LIDAR_TOP sweep files" in w for w in warnings), warnings
    assert len(warnings) == 6, warnings
    assert [(r.keyframes, r.sweeps, r.images, r.boxes, r.lanes) for r in results] == [(3, 3, 18, 6, 0), (2, 2, 12, 0, 0)]
    for scene in ("scene-0001", "scene-0002"):
        with SceneLog(imported[scene]) as full, SceneLog(tmp_path / "out" / f"{scene}.mcap") as extract:
            assert [kf.token for kf in extract.info.keyframes] == [kf.token for kf in full.info.keyframes]
            assert list(extract.info.sweep_timestamps_ns) == [kf.lidar_timestamp_ns for kf in full.info.keyframes]
            assert extract.info.cameras == full.info.cameras
            for index in range(full.num_keyframes):
                a, b = full.keyframe(index), extract.keyframe(index)
                np.testing.assert_array_equal(a.sweep.points, b.sweep.points)
                np.testing.assert_array_equal(a.sweep.T_global_from_ego, b.sweep.T_global_from_ego)
                assert {c: a.images[c].data for c in a.images} == {c: b.images[c].data for c in b.images}
                if a.annotations is None:
                    assert b.annotations is None
                    continue
                want, got = a.annotations.to_pydict(), b.annotations.to_pydict()
                assert got.pop("attribute") == [""] * len(want.pop("attribute"))  # no attribute table
                assert got == want


def test_a_cut_off_image_is_imported_with_a_warning_and_fails_only_its_decode(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    tiny = tn.write_tiny_nuscenes(tmp_path / "root", with_map=False)
    cut = sorted((tiny.dataroot / "samples" / "CAM_BACK").glob("scene-0001__*.jpg"))[1]  # keyframe 1's CAM_BACK
    whole = cut.read_bytes()
    cut.write_bytes(whole[: len(whole) // 2])
    with caplog.at_level(logging.WARNING):
        (result, _) = import_nuscenes(tiny.dataroot, tmp_path / "out", version=tn.VERSION)
    warnings = [r.getMessage() for r in caplog.records if "end-of-image marker" in r.getMessage()]
    assert len(warnings) == 1 and "scene scene-0001: 1 image file(s)" in warnings[0] and cut.name in warnings[0], warnings
    with SceneLog(result.path) as log:
        assert log.decode_image(log.keyframe(0).images["CAM_BACK"]).shape == (tn.IMAGE_H, tn.IMAGE_W, 3)
        image = log.keyframe(1).images["CAM_BACK"]
        assert image.data == whole[: len(whole) // 2]  # written as it came: the log is a faithful copy
        with pytest.raises(SensorLogError, match=r"topic /CAM_BACK/image, .*cannot be decoded"):
            log.decode_image(image)


def test_the_tables_read_as_the_devkit_reads_them(tiny: tn.TinyNuScenes) -> None:
    nusc = _devkit().NuScenes(version=tn.VERSION, dataroot=str(tiny.dataroot), verbose=False)
    from nuscenes.eval.detection.utils import category_to_detection_name

    tables = NuScenesTables(tiny.dataroot, tn.VERSION)
    for ann in nusc.sample_annotation:
        np.testing.assert_array_equal(tables.box_velocity(ann["token"]), nusc.box_velocity(ann["token"]))
        assert tables.get("sample_annotation", ann["token"])["category_name"] == ann["category_name"]
    for sample in nusc.sample:
        ours = tables.get("sample", sample["token"])
        assert ours["data"] == sample["data"] and ours["anns"] == sample["anns"]
    for sd in nusc.sample_data:
        ours = tables.get("sample_data", sd["token"])
        assert (ours["channel"], ours["sensor_modality"]) == (sd["channel"], sd["sensor_modality"])
    names = set(DETECTION_NAMES) | {"animal", "vehicle.emergency.police", "movable_object.debris", "static_object.bicycle_rack"}
    assert {n: DETECTION_NAMES.get(n) for n in names} == {n: category_to_detection_name(n) for n in names}


def test_a_dangling_token_names_the_table_and_the_record(tmp_path: Path) -> None:
    tiny = tn.write_tiny_nuscenes(tmp_path / "root", with_map=False)
    table = tiny.dataroot / tn.VERSION / "sample_annotation.json"
    rows = json.loads(table.read_text())
    rows[0]["instance_token"] = "inst-nope"
    table.write_text(json.dumps(rows))
    with pytest.raises(DatasetError, match=r"instance\.json: no record with token 'inst-nope' \(referenced by sample_annotation ann-car-0\)"):
        import_nuscenes(tiny.dataroot, tmp_path / "out", version=tn.VERSION)
    (tiny.dataroot / "v1.0-other").mkdir()
    (tiny.dataroot / "v1.0-other" / "scene.json").write_text("[]")
    with pytest.raises(DatasetError, match=r"several table folders: v1\.0-mini, v1\.0-other\); pass --version"):
        import_nuscenes(tiny.dataroot, tmp_path / "out")


def test_a_sweep_in_another_layout_than_declared_is_refused_not_misread(tmp_path: Path) -> None:
    tiny = tn.write_tiny_nuscenes(tmp_path / "root", with_map=False)
    out = tmp_path / "out"
    lidar = tiny.lidar_files[3]
    points = np.fromfile(lidar, dtype=np.float32).reshape(-1, 5)
    points[: len(points) // 5 * 5, :4].tofile(lidar)  # x y z intensity only, a point count that is a multiple of 5
    with pytest.raises(DatasetError, match=rf"{lidar.name}: .* points are implausible .*fileformat 'pcd': 5 float32 per point"):
        import_nuscenes(tiny.dataroot, out, version=tn.VERSION)
    table = tiny.dataroot / tn.VERSION / "sample_data.json"
    rows = json.loads(table.read_text())
    for row in rows:
        if row["filename"].endswith(".pcd.bin"):
            row["fileformat"] = "bin4"
    table.write_text(json.dumps(rows))
    with pytest.raises(DatasetError, match=r"sample_data\.json: LIDAR_TOP sample_data .* declares fileformat 'bin4'"):
        import_nuscenes(tiny.dataroot, out, version=tn.VERSION)
    assert not out.exists() or not any(out.iterdir())


def test_without_the_devkit_the_import_works_and_only_lanes_are_left_out(
        tiny: tn.TinyNuScenes, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setitem(sys.modules, "nuscenes.map_expansion.arcline_path_utils", None)  # as if not installed
    with caplog.at_level(logging.WARNING):
        (result,) = import_nuscenes(tiny.dataroot, tmp_path, version=tn.VERSION, scenes=["scene-0001"])
    assert (result.keyframes, result.boxes, result.lanes) == (3, 6, 0)
    assert any("lanes need nuscenes-devkit (pip install 'cm3d[nuscenes]')" in r.getMessage() for r in caplog.records)
