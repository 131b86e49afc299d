"""Real data (skips when the shared data is absent): nuScenes CAM_FRONT boxes, AV2 lane headings, AV2 motion.

Measured 2026-12-12 (first version): AV2 snippet median lane-heading error vs GT for vehicles
within 2 m of a lane (mod 180 deg) printed by the test; nuScenes CAM_FRONT: cars and pedestrians lifted.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from cm3d_pipeline.geometry import wrap_angle
from cm3d_pipeline.importers.av2 import import_av2
from cm3d_pipeline.importers.nusc_sample import import_nusc_sample
from cm3d_pipeline.labeling.accumulate import accumulate_sweeps, lidar_to_global
from cm3d_pipeline.labeling.config import LabelingConfig, LiftConfig, MotionConfig
from cm3d_pipeline.labeling.ground import estimate_ground
from cm3d_pipeline.labeling.lanes import LaneIndex
from cm3d_pipeline.labeling.lifting import FrameGeometry, cuboids_from_point_groups, lift_frame
from cm3d_pipeline.labeling.priors import load_shape_priors
from cm3d_pipeline.sensors.reader import SceneLog
from tests.labeling3d._helpers import gt_point_groups, projected_gt_masks

VEHICLES = ("car", "truck", "bus", "trailer", "construction_vehicle")


@pytest.fixture(scope="module")
def nusc_log(nusc_sample_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return Path(import_nusc_sample(nusc_sample_dir, tmp_path_factory.mktemp("nusc"))[0].path)


@pytest.fixture(scope="module")
def av2_log(av2_log_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return Path(import_av2(av2_log_dir, tmp_path_factory.mktemp("av2"))[0].path)


def test_nuscenes_cam_front_cars_and_pedestrians_get_boxes(nusc_log: Path) -> None:
    with SceneLog(nusc_log) as log:
        frame = log.keyframe(0)
        masks = projected_gt_masks(frame, ["CAM_FRONT"], classes=("car", "pedestrian"))
        points = accumulate_sweeps(log.sweeps(0, 3), frame.T_ego_from_lidar)
        lanes = LaneIndex.build(log.lanes)
    result = lift_frame(masks, points, FrameGeometry.from_keyframe(frame), lanes, load_shape_priors(), LiftConfig())
    classes = result.boxes.column("class").to_pylist()
    assert classes.count("car") >= 3 and classes.count("pedestrian") >= 1
    gt = frame.annotations
    row_of = {t: i for i, t in enumerate(gt.column("track_id").to_pylist())}
    g = np.array([row_of[masks.column("prompt")[int(r)].as_py()] for r in result.mask_rows])
    err = np.hypot(result.boxes.column("x").to_numpy() - gt.column("x").to_numpy()[g],
                   result.boxes.column("y").to_numpy() - gt.column("y").to_numpy()[g])
    # Projected GT masks ignore occlusion, so hidden objects collect the occluder's points; the
    # visible ones must be lifted onto their object.
    on_object = err < np.where(np.array(classes) == "car", 2.5, 1.0)
    cars = int(np.sum(on_object & (np.array(classes) == "car")))
    peds = int(np.sum(on_object & (np.array(classes) == "pedestrian")))
    print(f"nuScenes CAM_FRONT: {len(classes)} boxes, {cars} cars and {peds} pedestrians within 2.5 / 1.0 m of GT")
    # The sample has one sweep and no map (headings fixed), and few unoccluded cars with points.
    assert cars >= 2 and peds >= 3 and np.all(np.isfinite(err))


def test_av2_lane_headings_agree_with_gt(av2_log: Path) -> None:
    with SceneLog(av2_log) as log:
        frame = log.keyframe(0)
        points = accumulate_sweeps(log.sweeps(0, 1), frame.T_ego_from_lidar)
        lanes = LaneIndex.build(log.lanes)
    assert len(lanes) > 0
    geometry = FrameGeometry.from_keyframe(frame)
    pts = lidar_to_global(points, geometry.T_global_from_lidar)
    gt = frame.annotations
    groups, rows = gt_point_groups(pts, gt, min_points=5)
    classes = [gt.column("class")[r].as_py() for r in rows]
    veh = [i for i, c in enumerate(classes) if c in VEHICLES]
    boxes = cuboids_from_point_groups(pts, [groups[i] for i in veh], [classes[i] for i in veh], np.ones(len(veh)),
                                      geometry, lanes, load_shape_priors(), LiftConfig(lane_max_distance_m=2.0))
    gt_rows = np.array(rows)[veh]
    on_lane = np.array(boxes.column("heading_source").to_pylist()) == "lane"
    err = np.degrees(np.abs(wrap_angle(2 * (boxes.column("yaw").to_numpy() - gt.column("yaw").to_numpy()[gt_rows]))) / 2)
    median = float(np.median(err[on_lane]))
    print(f"AV2: {on_lane.sum()} vehicles on lanes, median heading error {median:.2f} deg (mod 180)")
    assert on_lane.sum() >= 5 and median < 10.0


def test_av2_motion_gives_moving_cars_their_velocity_and_facing(av2_log: Path) -> None:
    """The real check of `+motion` that the one-sweep nuScenes sample cannot give: AV2 sweep 1 with
    sweep 0 (0.1 s earlier), no map, GT boxes as the objects' point groups. Moving cars must get
    their velocity and, from it, the way they face; static objects must stay static.
    Measured 2026-12-17: 6 of 7 cars over 3 m/s found (a 4.3 m/s one moves 0.4 m in 0.1 s), median
    velocity error 0.89 m/s (zero velocity: 8.8), all facing within 16 deg (without motion 3 of
    the 6 face backwards); 26 of 26 static objects at 0 (22 before the speed disc and the
    sideways check: a parked motorcycle at 20 m/s, a parked car at 17 m/s across its length)."""
    config = LabelingConfig()
    with SceneLog(av2_log) as log:
        frame = log.keyframe(1)
        points = accumulate_sweeps(log.sweeps(1, 2, "past"), frame.T_ego_from_lidar)
    geometry = FrameGeometry.from_keyframe(frame)
    pts = lidar_to_global(points, geometry.T_global_from_lidar)
    assert np.allclose(np.unique(np.round(points[:, 4], 3)), [0.0, 0.1])  # the keyframe sweep and one 0.1 s older
    now = np.flatnonzero(np.abs(points[:, 4]) < 1e-4)
    gt = frame.annotations
    groups, rows = gt_point_groups(pts[now], gt, min_points=10)
    groups = [now[g] for g in groups]
    classes = [gt.column("class")[r].as_py() for r in rows]
    ground = estimate_ground(pts, config.ground)

    def lift(motion: MotionConfig | None) -> pa.Table:
        return cuboids_from_point_groups(pts, groups, classes, np.ones(len(rows)), geometry, None, load_shape_priors(),
                                         config.lift, time_lag=points[:, 4], ground=ground, motion=motion)

    moving, static = lift(config.motion), lift(None)
    gt_v = np.stack([gt.column("vx").to_numpy()[rows], gt.column("vy").to_numpy()[rows]], 1)
    speed = np.hypot(*gt_v.T)
    v = np.stack([moving.column("vx").to_numpy(), moving.column("vy").to_numpy()], 1)
    err = np.hypot(*(v - gt_v).T)
    cars = (np.array(classes) == "car") & (speed > 3.0)
    found = cars & (np.hypot(*v.T) > 0)
    gt_yaw = gt.column("yaw").to_numpy()[rows]
    facing_err = np.degrees(np.abs(wrap_angle(moving.column("yaw").to_numpy() - gt_yaw)))
    facing_err_static = np.degrees(np.abs(wrap_angle(static.column("yaw").to_numpy() - gt_yaw)))
    still = speed < 0.5
    print(f"AV2 motion: {found.sum()} of {cars.sum()} cars over 3 m/s found moving, velocity error median "
          f"{np.median(err[found]):.2f} m/s (zero velocity: {np.median(speed[found]):.2f}), facing error max "
          f"{facing_err[found].max():.1f} deg (without motion {np.sort(facing_err_static[found]).round(0)}); "
          f"{int((np.hypot(*v[still].T) == 0).sum())} of {still.sum()} static objects at 0")
    assert cars.sum() == 7 and found.sum() >= 6
    assert np.median(err[found]) < 1.0 and err[found].max() < 2.0
    assert facing_err[found].max() < 30.0  # every found car faces its motion ...
    assert (facing_err_static[found] > 90).sum() >= 3  # ... where the ego's heading points half of them backwards
    assert still.sum() == 26 and np.all(np.hypot(*v[still].T) == 0)
