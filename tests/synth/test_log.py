"""Written logs read back with SceneLog: structure, exact ground truth, instance images, determinism."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from cm3d_pipeline.boxes import box_corners, points_in_boxes
from cm3d_pipeline.classes import CLASSES
from cm3d_pipeline.errors import Cm3dError
from cm3d_pipeline.geometry import invert_transform, transform_points
from cm3d_pipeline.sensors import SceneLog
from cm3d_pipeline.synth.config import NUSCENES_RIG
from cm3d_pipeline.synth.generate import generate_scene, generate_scenes, sensor_boxes
from cm3d_pipeline.synth.raycast import first_hits
from cm3d_pipeline.synth.world import instance_of_track

from .conftest import SMALL


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_log_structure(default_log, default_scene) -> None:
    with SceneLog(default_log) as log:
        info = log.info
        assert info.dataset == "synthetic" and info.has_annotations and info.has_map and info.has_instances
        assert log.num_keyframes == 6 and len(info.sweep_timestamps_ns) == 30
        assert info.cameras == tuple(m.name for m in NUSCENES_RIG)
        kinds = {lane.kind for lane in log.lanes}
        assert kinds == {"lane", "lane_connector"} and len(log.lanes) == len(default_scene.network.lanes)
        assert log.cameras["CAM_BACK"].K[0, 0] == pytest.approx(809.2 / 2)
        classes = set()
        for k in range(log.num_keyframes):
            frame = log.keyframe(k)
            assert set(frame.images) == set(info.cameras) and set(frame.instances) == set(info.cameras)
            image = log.decode_image(frame.images["CAM_FRONT"])
            assert image.shape == (450, 800, 3)
            ann = frame.annotations
            assert ann.num_rows == len(default_scene.tracks)
            classes |= set(ann.column("class").to_pylist())
            assert 20_000 < len(frame.sweep.points) < 40_000 and frame.sweep.ring is not None
        assert classes == set(CLASSES)
        past = log.sweeps(0, 3, "past")
        assert len(past) == 3 and len({s.timestamp_ns for s in past}) == 3


def test_num_points_equals_points_in_boxes_on_the_read_back_sweep(default_log) -> None:
    with SceneLog(default_log) as log:
        for k in (0, 3, 5):
            frame = log.keyframe(k)
            T = frame.sweep.T_global_from_ego @ frame.T_ego_from_lidar
            pts = transform_points(T, frame.sweep.points.astype(np.float64))
            ann = frame.annotations.to_pydict()
            centre = np.stack([ann["x"], ann["y"], ann["z"]], axis=1)
            size = np.stack([ann["length"], ann["width"], ann["height"]], axis=1)
            counts = points_in_boxes(pts, centre, size, np.array(ann["yaw"])).sum(axis=1)
            assert counts.tolist() == ann["num_points"]
            assert sum(n > 0 for n in ann["num_points"]) >= 15


def test_annotations_match_the_world(default_log, default_scene) -> None:
    with SceneLog(default_log) as log:
        frame = log.keyframe(2)
        ann = frame.annotations.to_pydict()
        t = frame.timestamp_ns
        boxes = default_scene.object_boxes(t)
        vel = default_scene.object_velocities(t)
        order = [instance_of_track(tid) - 1 for tid in ann["track_id"]]
        assert sorted(order) == list(range(len(default_scene.tracks)))
        assert np.allclose(np.stack([ann["x"], ann["y"], ann["z"]], 1), boxes.centre[order])
        assert np.allclose(np.stack([ann["vx"], ann["vy"]], 1), vel[order])
        assert all(a == default_scene.tracks[i].attribute for a, i in zip(ann["attribute"], order))
        assert np.allclose(frame.sweep.T_global_from_ego, default_scene.ego_pose(t))


def _project(K: np.ndarray, T_cam_from_global: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cam = points @ T_cam_from_global[:3, :3].T + T_cam_from_global[:3, 3]
    uv = cam[:, :2] / cam[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    return uv, cam[:, 2]


def test_instance_images_agree_with_the_boxes(default_log, default_scene) -> None:
    import cv2

    with SceneLog(default_log) as log:
        frame = log.keyframe(1)
        checked_centres = checked_hulls = 0
        for cam_name, cam in log.cameras.items():
            ids = log.decode_instances(frame, cam_name)
            t_cam = frame.ref.camera_timestamps_ns[cam_name]
            T_global_from_cam = frame.T_global_from_ego_at_camera[cam_name] @ cam.T_ego_from_camera
            T_cam = invert_transform(T_global_from_cam)
            surfaces = sensor_boxes(default_scene, t_cam, with_ego_body=False)
            annotated = default_scene.object_boxes(t_cam)
            assert set(np.unique(ids)) <= {0} | set(annotated.instance.tolist())
            for b in range(len(annotated)):
                k = int(annotated.instance[b])
                corners = box_corners(annotated.centre[b], annotated.size[b], annotated.yaw[b])[0]
                uv, depth = _project(cam.K, T_cam, corners)
                mask = ids == k
                if depth.min() > 0.5 and mask.any():  # every pixel of the instance lies in the projected box
                    hull = cv2.convexHull(uv.astype(np.float32))
                    vs, us = np.nonzero(mask)
                    inside = [cv2.pointPolygonTest(hull, (float(u), float(v)), True) >= -1.5 for u, v in zip(us[::7], vs[::7])]
                    assert all(inside), f"{cam_name}: instance {k} spills outside its box"
                    checked_hulls += 1
                (uc, vc), zc = (x[0] for x in _project(cam.K, T_cam, annotated.centre[b][None]))
                if zc < 1.0 or not (2 <= uc < cam.width - 2 and 2 <= vc < cam.height - 2):
                    continue
                ray = annotated.centre[b] - T_global_from_cam[:3, 3]
                _, hit, _ = first_hits(T_global_from_cam[:3, 3], (ray / np.linalg.norm(ray))[None], surfaces)
                u, v = int(round(uc)), int(round(vc))
                if hit[0] == b:  # the centre is visible: its pixel carries the box's id
                    assert k in ids[v - 1:v + 2, u - 1:u + 2], f"{cam_name}: visible instance {k} missing at its centre"
                    checked_centres += 1
                else:  # hidden behind something else: not this id there
                    assert ids[v, u] != k or hit[0] < 0
        assert checked_centres >= 10 and checked_hulls >= 10


def test_same_seed_same_bytes_other_seed_other_world(tmp_path: Path) -> None:
    a = generate_scene(tmp_path / "a" / "synth-0000.mcap", SMALL, seed=3, name="synth-0000")
    b = generate_scene(tmp_path / "b" / "synth-0000.mcap", SMALL, seed=3, name="synth-0000")
    c = generate_scene(tmp_path / "c" / "synth-0000.mcap", SMALL, seed=4, name="synth-0000")
    assert _sha(a) == _sha(b) != _sha(c)
    with SceneLog(a) as la, SceneLog(c) as lc:
        pa, pc = la.keyframe(0).sweep.points, lc.keyframe(0).sweep.points
        assert pa.shape != pc.shape or not np.array_equal(pa, pc)
        assert la.keyframe(0).images["CAM_FRONT"].data != lc.keyframe(0).images["CAM_FRONT"].data
    # the image size is a camera setting only: the world and the LiDAR do not move
    d = generate_scene(tmp_path / "d" / "synth-0000.mcap", SMALL.with_overrides(image_width=200, image_height=100), seed=3,
                       name="synth-0000")
    with SceneLog(a) as la, SceneLog(d) as ld:
        assert np.array_equal(la.keyframe(1).sweep.points, ld.keyframe(1).sweep.points)
        assert la.keyframe(1).annotations.equals(ld.keyframe(1).annotations)


def test_generate_scenes_names_and_overwrite(tmp_path: Path) -> None:
    cfg = SMALL.with_overrides(num_keyframes=1, image_width=160, image_height=90)
    paths = generate_scenes(tmp_path, 2, seed=7, config=cfg)
    assert [p.name for p in paths] == ["synth-0000.mcap", "synth-0001.mcap"]
    with SceneLog(paths[1]) as log:
        assert log.name == "synth-0001" and log.num_keyframes == 1
        assert log.keyframe(0).ref.token == "synth-0001-kf00"
    with pytest.raises(Cm3dError):
        generate_scenes(tmp_path, 2, seed=7, config=cfg)
    assert generate_scenes(tmp_path, 1, seed=7, config=cfg, overwrite=True) == paths[:1]
    assert _sha(paths[0]) != _sha(paths[1])


def test_camera_stagger_writes_each_camera_at_its_own_time(tmp_path: Path) -> None:
    import dataclasses

    cfg = dataclasses.replace(SMALL, timing=dataclasses.replace(SMALL.timing, camera_stagger_ms=8.0))
    path = generate_scene(tmp_path / "stagger.mcap", cfg, seed=2)
    with SceneLog(path) as log:
        frame = log.keyframe(1)
        offsets = [t - frame.timestamp_ns for t in frame.ref.camera_timestamps_ns.values()]
        assert offsets == [i * 8_000_000 for i in range(6)]
        poses = [frame.T_global_from_ego_at_camera[c][:2, 3] for c in log.info.cameras]
        assert np.linalg.norm(poses[-1] - poses[0]) > 0.01  # the ego moved between the first and the last image
