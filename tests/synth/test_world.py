"""The in-memory world: population, no overlaps, headings from lanes, motion, ego trajectory, id rule."""

from __future__ import annotations

import collections

import numpy as np
import pytest

from cm3d_pipeline.classes import CLASSES
from cm3d_pipeline.errors import Cm3dError
from cm3d_pipeline.geometry import wrap_angle
from cm3d_pipeline.synth._occupancy import footprint_corners, rectangles_overlap
from cm3d_pipeline.synth.config import SynthConfig
from cm3d_pipeline.synth.generate import build_scene, scene_seed
from cm3d_pipeline.synth.profiles import CLASS_PROFILES
from cm3d_pipeline.synth.world import instance_of_track, track_id_for

VEHICLES = ("car", "truck", "bus", "trailer", "construction_vehicle")
ATTRIBUTES = {
    "car": {"vehicle.moving", "vehicle.stopped", "vehicle.parked"}, "pedestrian": {"pedestrian.moving", "pedestrian.standing"},
    "bicycle": {"cycle.with_rider", "cycle.without_rider"}, "motorcycle": {"cycle.with_rider", "cycle.without_rider"},
    "traffic_cone": {""}, "barrier": {""},
}


def test_class_table_covers_the_detection_classes() -> None:
    assert tuple(CLASS_PROFILES) == CLASSES
    assert all(len(p.mean_wlh_m) == 3 and p.colours_bgr for p in CLASS_PROFILES.values())


def test_all_classes_with_plausible_sizes_and_attributes(default_scene) -> None:
    counts = collections.Counter(t.cls for t in default_scene.tracks)
    assert set(counts) == set(CLASSES), f"missing {set(CLASSES) - set(counts)}"
    assert len(default_scene.tracks) >= 40 and len(default_scene.statics) > 10
    for t in default_scene.tracks:
        mean = np.array(CLASS_PROFILES[t.cls].mean_lwh_m)
        ratio = np.array(t.size_lwh_m) / mean
        assert np.all((ratio > 0.6) & (ratio < 1.5)), (t.cls, t.size_lwh_m)
        assert t.attribute in ATTRIBUTES.get(t.cls, {"vehicle.moving", "vehicle.stopped", "vehicle.parked"})
        assert (t.motion.speed_mps > 0) == (t.attribute in ("vehicle.moving", "pedestrian.moving", "cycle.with_rider"))
    moving = [t for t in default_scene.tracks if t.motion.speed_mps > 0]
    assert {t.cls for t in moving} >= {"car", "pedestrian"}


def test_no_two_boxes_overlap_at_any_sweep(default_scene) -> None:
    for ts in default_scene.sweep_times_ns:
        b = default_scene.object_boxes(ts)
        s = default_scene.static_boxes()
        x = np.concatenate([b.centre[:, 0], s.centre[:, 0]])
        y = np.concatenate([b.centre[:, 1], s.centre[:, 1]])
        yaw = np.concatenate([b.yaw, s.yaw])
        size = np.concatenate([b.size, s.size])
        feet = np.stack([footprint_corners(x[i], y[i], yaw[i], size[i, 0], size[i, 1]) for i in range(len(x))])
        i, j = np.triu_indices(len(x), 1)
        hits = rectangles_overlap(feet[i], feet[j])
        assert not hits.any(), f"boxes {i[hits][:3]} and {j[hits][:3]} overlap at {ts}"


def test_vehicle_headings_follow_the_nearest_lane(default_scene) -> None:
    lane_xy, lane_yaw = default_scene.network.lane_poses()
    t0 = default_scene.keyframe_times_ns[0]
    boxes = default_scene.object_boxes(t0)
    checked = 0
    for k, track in enumerate(default_scene.tracks):
        if track.cls not in VEHICLES + ("barrier",):
            continue
        d = np.linalg.norm(lane_xy - boxes.centre[k, :2], axis=1)
        diff = np.abs(np.asarray(wrap_angle(lane_yaw - boxes.yaw[k])))
        if track.cls == "barrier":  # defined only up to 180 degrees
            diff = np.minimum(diff, np.pi - diff)
        near = d < 4.0
        assert near.any() and diff[near].min() < np.radians(8), f"{track.track_id} ({track.cls}) is off every lane"
        ambiguous = np.ptp(np.unwrap(lane_yaw[d < 2.5])) > np.radians(20) if (d < 2.5).any() else False
        if not ambiguous:  # outside the junction, the single nearest lane pose decides
            assert diff[np.argmin(d)] < np.radians(8), f"{track.track_id} ({track.cls}) vs its nearest lane"
            checked += 1
    assert checked >= 15


def test_moving_objects_move_with_their_velocity(default_scene) -> None:
    times = default_scene.keyframe_times_ns
    boxes = [default_scene.object_boxes(t) for t in times]
    vel = [default_scene.object_velocities(t) for t in times]
    mid = [default_scene.object_velocities((a + b) // 2) for a, b in zip(times[:-1], times[1:])]
    dt = (times[1] - times[0]) * 1e-9
    for k, track in enumerate(default_scene.tracks):
        for a in range(len(times) - 1):
            step = boxes[a + 1].centre[k, :2] - boxes[a].centre[k, :2]
            expected = (vel[a][k] + 4 * mid[a][k] + vel[a + 1][k]) / 6 * dt  # Simpson's rule
            assert np.linalg.norm(step - expected) < 0.05 + 0.01 * np.linalg.norm(expected), track.track_id
        if track.motion.speed_mps == 0:
            assert np.allclose(boxes[-1].centre[k], boxes[0].centre[k])


def test_ego_drives_smoothly_along_a_lane(default_scene) -> None:
    poses = np.array([default_scene.ego_pose(t) for t in default_scene.sweep_times_ns])
    yaw = np.unwrap(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))
    step = np.linalg.norm(np.diff(poses[:, :2, 3], axis=0), axis=1)
    assert np.all(np.abs(np.diff(yaw)) < 0.1) and np.all(np.abs(np.diff(yaw, 2)) < 0.02)
    assert np.all(step > 0.2) and np.all(step < 1.2)  # 2-12 m/s at 10 Hz
    heading = np.arctan2(np.diff(poses[:, 1, 3]), np.diff(poses[:, 0, 3]))
    assert np.all(np.abs(np.asarray(wrap_angle(heading - 0.5 * (yaw[1:] + yaw[:-1])))) < 0.02)  # yaw from the path
    assert np.allclose(poses[:, 2, 3], 0) and np.allclose(poses[:, 2, :3], [0, 0, 1])


def test_seeds_are_deterministic_and_distinct() -> None:
    cfg = SynthConfig()
    a, b = build_scene(cfg, 5, "synth-0005"), build_scene(cfg, 5, "synth-0005")
    t = a.keyframe_times_ns[-1]
    assert np.array_equal(a.object_boxes(t).centre, b.object_boxes(t).centre)
    c = build_scene(cfg, 6, "synth-0006")
    assert not np.allclose(a.network.junction_xy, c.network.junction_xy)
    assert scene_seed(0, 0) != scene_seed(0, 1) != scene_seed(1, 0)


def test_instance_id_rule_round_trips() -> None:
    assert track_id_for("synth-0003", 7) == "synth-0003:0007"
    assert instance_of_track("synth-0003:0007") == 7
    with pytest.raises(Cm3dError):
        track_id_for("synth-0003", 70000)
    with pytest.raises(Cm3dError):
        instance_of_track("car-1")
