"""`cm3d import nusc-sample` on the real nuScenes keyframe (scene-0061): a round trip through the log.

Measured when this test was written: all 68 mapped boxes hold exactly their num_lidar_pts points when
counted with the boxes upright in the global frame (worst diff 0); counting with the boxes
upright in the LiDAR frame instead (mmdet3d's convention) gives 97 % within 2, worst -16 (a
495-point car), which is why the log keeps the global-frame boxes.
"""

from __future__ import annotations

import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest

from cm3d_pipeline.boxes import barriers_from_nuscenes, box_corners
from cm3d_pipeline.errors import Cm3dError, DatasetError
from cm3d_pipeline.importers.nusc_sample import import_nusc_sample
from cm3d_pipeline.sensors import SceneLog
from tests.importers.roundtrip import agreement, boxes_in_lidar, pinhole, point_counts, project_through_log

PKL = "n015-2018-07-24-11-22-45+0800.pkl"
RELEVANT_ATTRIBUTES = {
    "car": {"vehicle.moving", "vehicle.parked", "vehicle.stopped"}, "truck": {"vehicle.moving", "vehicle.parked", "vehicle.stopped"},
    "bus": {"vehicle.moving", "vehicle.parked", "vehicle.stopped"}, "trailer": {"vehicle.moving", "vehicle.parked", "vehicle.stopped"},
    "construction_vehicle": {"vehicle.moving", "vehicle.parked", "vehicle.stopped"},
    "pedestrian": {"pedestrian.moving", "pedestrian.standing", "pedestrian.sitting_lying_down"},
    "bicycle": {"cycle.with_rider", "cycle.without_rider"}, "motorcycle": {"cycle.with_rider", "cycle.without_rider"},
    "traffic_cone": {""}, "barrier": {""},
}


@pytest.fixture(scope="module")
def sample_info(nusc_sample_dir: Path) -> dict:
    with open(nusc_sample_dir / PKL, "rb") as f:
        return pickle.load(f)["data_list"][0]


@pytest.fixture(scope="module")
def imported(nusc_sample_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("nusc_sample")
    (result,) = import_nusc_sample(nusc_sample_dir, out, scene_name="scene-0061")
    assert result.path == out / "scene-0061.mcap"
    assert (result.keyframes, result.sweeps, result.images, result.boxes) == (1, 1, 6, 68)
    assert result.dropped == {"label -1": 1}  # the 69th box has no detection class
    return result.path


def test_points_in_boxes_match_num_lidar_pts(imported: Path, sample_info: dict) -> None:
    with SceneLog(imported) as log:
        frame = log.keyframe(0)
    kept = [inst for inst in sample_info["instances"] if inst["bbox_label_3d"] >= 0]
    expected = np.array([inst["num_lidar_pts"] for inst in kept])
    np.testing.assert_array_equal(frame.annotations.column("num_points").to_numpy(), expected)
    fraction, worst, index = agreement(point_counts(frame, upright_in="global"), expected)
    print(f"nusc-sample: {fraction:.1%} of {len(expected)} boxes within 2 points, worst diff {worst} (box {index})")
    assert fraction >= 0.95 and abs(worst) <= 2


def test_boxes_and_velocities_round_trip_to_the_pickle(imported: Path, sample_info: dict) -> None:
    with SceneLog(imported) as log:
        frame = log.keyframe(0)
    kept = [inst for inst in sample_info["instances"] if inst["bbox_label_3d"] >= 0]
    bbox = np.array([inst["bbox_3d"] for inst in kept])
    centre, lwh, yaw = boxes_in_lidar(frame)
    np.testing.assert_allclose(centre, bbox[:, :3], atol=1e-6)
    # Barriers turn a quarter to cm3d's way round (length = the long side); the rectangle is the same.
    names = frame.annotations.column("class").to_pylist()
    length, width, expected_yaw = barriers_from_nuscenes(names, bbox[:, 3], bbox[:, 4], bbox[:, 6])
    barrier = np.array(names) == "barrier"
    assert barrier.sum() >= 5 and np.all(lwh[barrier, 0] >= lwh[barrier, 1]) and np.any(bbox[barrier, 3] < bbox[barrier, 4])
    np.testing.assert_allclose(lwh, np.c_[length, width, bbox[:, 5]], atol=1e-6)
    np.testing.assert_allclose(np.angle(np.exp(1j * (yaw - expected_yaw))), 0.0, atol=1e-6)
    np.testing.assert_allclose(box_corners(centre[barrier], lwh[barrier], yaw[barrier]),
                               _same_corners(box_corners(bbox[barrier, :3], bbox[barrier, 3:6], bbox[barrier, 6]),
                                             box_corners(centre[barrier], lwh[barrier], yaw[barrier])), atol=1e-6)
    T = np.linalg.inv(frame.sweep.T_global_from_ego @ frame.T_ego_from_lidar)
    ann = frame.annotations.to_pydict()
    v_lidar = np.c_[ann["vx"], ann["vy"], np.zeros(len(kept))] @ T[:3, :3].T
    v_pkl = np.array([inst["velocity"] for inst in kept], dtype=np.float64)
    ok = np.isfinite(v_pkl).all(1)
    np.testing.assert_allclose(v_lidar[ok, :2], v_pkl[ok], atol=1e-6)
    classes = {"car": 0, "truck": 1, "trailer": 2, "bus": 3, "construction_vehicle": 4, "bicycle": 5,
               "motorcycle": 6, "pedestrian": 7, "traffic_cone": 8, "barrier": 9}
    assert [classes[c] for c in ann["class"]] == [inst["bbox_label_3d"] for inst in kept]


def _same_corners(theirs: np.ndarray, ours: np.ndarray) -> np.ndarray:
    """`theirs` (B, 8, 3) reordered to the corner order of `ours`: nearest corner of the same box."""
    d = np.linalg.norm(ours[:, :, None] - theirs[:, None], axis=3)
    return np.take_along_axis(theirs, d.argmin(axis=2)[..., None], axis=1)


def test_attributes_are_valid_and_mostly_from_camera_instances(imported: Path) -> None:
    with SceneLog(imported) as log:
        ann = log.keyframe(0).annotations.to_pydict()
    for cls, attr in zip(ann["class"], ann["attribute"]):
        assert attr in RELEVANT_ATTRIBUTES[cls], (cls, attr)
    # Box 0 is a pedestrian whose CAM_FRONT instance has attr_label 3 (pedestrian.standing),
    # box 1 one with attr_label 2 (pedestrian.moving, velocity 1.26 m/s).
    assert ann["attribute"][:2] == ["pedestrian.standing", "pedestrian.moving"]


def test_cameras_reproduce_the_pickle_calibration(imported: Path, sample_info: dict) -> None:
    with SceneLog(imported) as log:
        frame = log.keyframe(0)
        assert sorted(frame.images) == sorted(sample_info["images"])
        assert log.decode_image(frame.images["CAM_BACK"]).shape == (900, 1600, 3)
    kept = [inst for inst in sample_info["instances"] if inst["bbox_label_3d"] >= 0]
    centres = np.array([inst["bbox_3d"][:3] for inst in kept])
    for cam, image in sample_info["images"].items():
        np.testing.assert_allclose(frame.cameras[cam].K, np.asarray(image["cam2img"]), atol=1e-9)
        assert frame.ref.camera_timestamps_ns[cam] == round(image["timestamp"] * 1e6) * 1000
        lidar2cam = np.asarray(image["lidar2cam"], dtype=np.float64)
        via_pkl = pinhole(np.asarray(image["cam2img"]), centres @ lidar2cam[:3, :3].T + lidar2cam[:3, 3])
        via_log = project_through_log(frame, cam, centres)
        front = via_pkl[:, 2] > 1.0
        assert front.any()
        np.testing.assert_allclose(via_log[front], via_pkl[front], atol=1e-3)  # pixels and depth


def test_default_scene_name_is_the_pickle_stem(nusc_sample_dir: Path, tmp_path: Path) -> None:
    (result,) = import_nusc_sample(nusc_sample_dir / PKL, tmp_path)
    assert result.scene == "n015-2018-07-24-11-22-45_0800"  # the log name, '+' made partition-key safe
    with SceneLog(result.path) as log:
        assert log.info.dataset == "nuscenes-sample" and log.info.keyframes[0].token == "ca9a282c9e77460f8360f564131a8af5"
    with pytest.raises(Cm3dError, match="already exists"):
        import_nusc_sample(nusc_sample_dir, tmp_path)
    import_nusc_sample(nusc_sample_dir, tmp_path, overwrite=True)


def _copy_without(src: Path, dst: Path, missing: str) -> Path:
    dst.mkdir()
    for path in src.iterdir():
        if missing not in path.name:
            (dst / path.name).symlink_to(path)
    return dst


def test_missing_pickle_or_lidar_file_fails_without_output(nusc_sample_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    no_pkl = _copy_without(nusc_sample_dir, tmp_path / "no_pkl", ".pkl")
    with pytest.raises(DatasetError, match="no_pkl: expected exactly one info .pkl"):
        import_nusc_sample(no_pkl, out)
    no_lidar = _copy_without(nusc_sample_dir, tmp_path / "no_lidar", "LIDAR_TOP")
    with pytest.raises(DatasetError, match=r"LIDAR_TOP__1532402927647951\.pcd\.bin: file listed in .*\.pkl is missing"):
        import_nusc_sample(no_lidar, out)
    assert not out.exists() or not any(out.iterdir())


@pytest.mark.parametrize("size", [1234, 1003])  # 1003 bytes: 250 whole float32s, i.e. 50 whole-looking points
def test_truncated_lidar_file_fails_without_partial_log(nusc_sample_dir: Path, tmp_path: Path, size: int) -> None:
    src = _copy_without(nusc_sample_dir, tmp_path / "src", "LIDAR_TOP")
    name = next(p.name for p in nusc_sample_dir.iterdir() if "LIDAR_TOP" in p.name)
    shutil.copyfile(nusc_sample_dir / name, src / name)
    with open(src / name, "r+b") as f:
        f.truncate(size)
    out = tmp_path / "out"
    with pytest.raises(DatasetError, match="not a whole number of 5-float32 points"):
        import_nusc_sample(src, out)
    assert list(out.iterdir()) == []  # neither the .mcap nor the hidden .partial remains


def test_lidar_sweeps_of_the_pickle_are_kept_with_their_own_poses(nusc_sample_dir: Path, tmp_path: Path) -> None:
    src = _copy_without(nusc_sample_dir, tmp_path / "src", ".pkl")
    with open(nusc_sample_dir / PKL, "rb") as f:
        info = pickle.load(f)
    sample = info["data_list"][0]
    sweep_file = "n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927597951.pcd.bin"
    (src / "sweeps" / "LIDAR_TOP").mkdir(parents=True)
    shutil.copyfile(nusc_sample_dir / sample["lidar_points"]["lidar_path"], src / "sweeps" / "LIDAR_TOP" / sweep_file)
    ego2global = np.array(sample["ego2global"])
    ego2global[0, 3] -= 0.5
    sample["lidar_sweeps"] = [{"timestamp": sample["timestamp"] - 0.05, "ego2global": ego2global.tolist(),
                               "lidar_points": {"lidar_path": f"sweeps/LIDAR_TOP/{sweep_file}",
                                                "lidar2ego": sample["lidar_points"]["lidar2ego"]}}]
    with open(src / "info.pkl", "wb") as f:
        pickle.dump(info, f)
    (result,) = import_nusc_sample(src, tmp_path / "out", scene_name="scene-0061")
    assert (result.keyframes, result.sweeps) == (1, 2)
    with SceneLog(result.path) as log:
        now, before = log.sweeps(0, 2, "past")
    assert now.timestamp_ns - before.timestamp_ns == 50_000_000
    np.testing.assert_allclose(now.T_global_from_ego[0, 3] - before.T_global_from_ego[0, 3], 0.5, atol=1e-6)


def _with_point_layout(nusc_sample_dir: Path, dst: Path, *, file_features: int, declared: int | None) -> tuple[Path, np.ndarray]:
    """A copy of the sample whose LiDAR file holds `file_features` float32 per point (a multiple of 5
    points, so that its size alone cannot tell 4 from 5) and whose pickle declares `declared`."""
    src = _copy_without(nusc_sample_dir, dst, "LIDAR_TOP")
    (src / PKL).unlink()
    with open(nusc_sample_dir / PKL, "rb") as f:
        info = pickle.load(f)
    sample = info["data_list"][0]
    name = Path(sample["lidar_points"]["lidar_path"]).name
    original = np.fromfile(nusc_sample_dir / name, dtype=np.float32).reshape(-1, 5)
    points = original[: len(original) // 5 * 5]
    points[:, :file_features].astype(np.float32).tofile(src / name)
    if declared is None:
        sample["lidar_points"].pop("num_pts_feats")
    else:
        sample["lidar_points"]["num_pts_feats"] = declared
    with open(src / PKL, "wb") as f:
        pickle.dump(info, f)
    return src, points


def test_a_declared_4_feature_point_file_is_read_as_4_features(nusc_sample_dir: Path, tmp_path: Path) -> None:
    src, points = _with_point_layout(nusc_sample_dir, tmp_path / "src", file_features=4, declared=4)
    (result,) = import_nusc_sample(src, tmp_path / "out", scene_name="scene-0061")
    with SceneLog(result.path) as log:
        sweep = log.keyframe(0).sweep
    np.testing.assert_array_equal(sweep.points, points[:, :4])
    assert sweep.ring is None


def test_a_4_feature_file_declared_as_5_features_is_refused_not_misread(nusc_sample_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    for declared in (5, None):  # stated, or absent (the nuScenes default, 5)
        src, _ = _with_point_layout(nusc_sample_dir, tmp_path / f"src{declared}", file_features=4, declared=declared)
        with pytest.raises(DatasetError, match=r"points are implausible .* num_pts_feats 5"):
            import_nusc_sample(src, out, scene_name="scene-0061")
    assert not out.exists() or list(out.iterdir()) == []
    bad, _ = _with_point_layout(nusc_sample_dir, tmp_path / "bad", file_features=4, declared=3)
    with pytest.raises(DatasetError, match=r"num_pts_feats is 3; expected an integer >= 4"):
        import_nusc_sample(bad, out)


def _with_camera_at_lidar_time(nusc_sample_dir: Path, dst: Path, lidar2cam_shift_m: float) -> Path:
    """A copy whose CAM_FRONT image is stamped at the LiDAR time, with the lidar2cam of a camera
    triggered with the LiDAR (inv(cam2ego) @ lidar2ego) rounded to float32 as calibration files
    store it (rigid to ~1e-7, not exactly), then moved by `lidar2cam_shift_m` along x."""
    src = _copy_without(nusc_sample_dir, dst, ".pkl")
    with open(nusc_sample_dir / PKL, "rb") as f:
        info = pickle.load(f)
    sample = info["data_list"][0]
    cam = sample["images"]["CAM_FRONT"]
    cam["timestamp"] = sample["timestamp"]
    lidar2ego = np.array(sample["lidar_points"]["lidar2ego"], dtype=np.float64)
    lidar2cam = (np.linalg.inv(np.array(cam["cam2ego"], dtype=np.float64)) @ lidar2ego).astype(np.float32).astype(np.float64)
    lidar2cam[0, 3] += lidar2cam_shift_m
    cam["lidar2cam"] = lidar2cam.tolist()
    with open(src / PKL, "wb") as f:
        pickle.dump(info, f)
    return src


def test_a_calibration_rigid_to_float_precision_imports_and_a_wrong_one_names_both_sensors(nusc_sample_dir: Path,
                                                                                           tmp_path: Path) -> None:
    near = _with_camera_at_lidar_time(nusc_sample_dir, tmp_path / "near", 0.0)
    (result,) = import_nusc_sample(near, tmp_path / "out", scene_name="scene-0061")
    assert result.images == 6
    wrong = _with_camera_at_lidar_time(nusc_sample_dir, tmp_path / "wrong", 0.02)
    with pytest.raises(Cm3dError, match=r"ego poses of LIDAR_TOP and CAM_FRONT at \d+ ns differ by 20\.\d+ mm .*tolerance 1 mm"):
        import_nusc_sample(wrong, tmp_path / "out2", scene_name="scene-0061")


def test_cm3d_import_prints_its_summary_once(nusc_sample_dir: Path, tmp_path: Path) -> None:
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "cm3d_pipeline.commands.cli", "import", "nusc-sample", str(nusc_sample_dir),
                           "--out", str(tmp_path / "out"), "--scene-name", "scene-0061"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    everything = done.stdout + done.stderr
    assert everything.count("scene-0061.mcap") == 1 and "scene-0061.mcap" in done.stdout
