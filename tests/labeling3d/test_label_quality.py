"""Label quality beyond the paper, on synthetic truth: ground, motion, fitted headings and centres, proposals."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest

from cm3d_pipeline.boxes import points_in_boxes
from cm3d_pipeline.geometry import wrap_angle
from cm3d_pipeline.labeling.accumulate import lidar_to_global
from cm3d_pipeline.labeling.bev import bev_boxes
from cm3d_pipeline.labeling.config import GroundConfig, LabelingConfig, MotionConfig, ablation_configs
from cm3d_pipeline.labeling.fusion import ScoreCalibration, fuse_boxes, match_bev
from cm3d_pipeline.labeling.ground import estimate_ground
from cm3d_pipeline.labeling.lifting import cuboids_from_point_groups, lift_frame
from cm3d_pipeline.labeling.motion import compensate, estimate_motion
from cm3d_pipeline.labeling.priors import load_shape_priors
from cm3d_pipeline.labeling.shape_fit import anchored_centre, choose_heading, lshape_axes

PRIORS = load_shape_priors("llm")
VEHICLES = ("car", "truck", "bus", "trailer", "construction_vehicle")
CONFIG = LabelingConfig()


def _gt_arrays(gt: pa.Table):
    centre = np.stack([gt.column(c).to_numpy() for c in ("x", "y", "z")], 1)
    lwh = np.stack([gt.column(c).to_numpy() for c in ("length", "width", "height")], 1)
    velocity = np.stack([gt.column("vx").to_numpy(), gt.column("vy").to_numpy()], 1)
    return centre, lwh, gt.column("yaw").to_numpy(), velocity


def _match(boxes: pa.Table, gt: pa.Table, max_m: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Per box, the nearest GT row (BEV) and whether it is within max_m."""
    d = np.hypot(boxes.column("x").to_numpy()[:, None] - gt.column("x").to_numpy()[None],
                 boxes.column("y").to_numpy()[:, None] - gt.column("y").to_numpy()[None])
    return d.argmin(axis=1), d.min(axis=1) < max_m


def test_ground_grid_is_within_5_cm_of_the_flat_synthetic_road(frame_data) -> None:
    frame, _, points, geometry, _ = frame_data
    pts = lidar_to_global(points, geometry.T_global_from_lidar)  # the synthetic ground is z = 0 (global)
    grid = estimate_ground(pts, GroundConfig())
    road = (np.hypot(pts[:, 0] - geometry.ego_xy[0], pts[:, 1] - geometry.ego_xy[1]) < 40) & (np.abs(pts[:, 2]) < 0.05)
    assert np.percentile(np.abs(grid.height_at(pts[road, :2])), 95) < 0.05
    centre, _, _, _ = _gt_arrays(frame.annotations)
    under = np.abs(grid.height_at(centre[:, :2]))  # under the objects, where the LiDAR sees no road
    assert np.median(under) < 0.02 and np.percentile(under, 75) < 0.1
    assert 0.01 < grid.measured_fraction < 1.0  # the rest is filled from the nearest measured cell


def test_ground_grid_follows_a_slope_under_a_parked_van() -> None:
    rng = np.random.default_rng(0)
    xy = rng.uniform(-30, 30, (40000, 2))
    road = 0.05 * xy[:, 0] + 0.02 * xy[:, 1] + rng.normal(0, 0.02, len(xy))  # a 5 % / 2 % slope
    van = rng.uniform([8, -1, 0], [13, 1, 2.2], (4000, 3))  # a 5 x 2 x 2.2 m box standing on it
    van[:, 2] += 0.05 * van[:, 0] + 0.02 * van[:, 1] + 0.3
    hidden = (xy[:, 0] > 8) & (xy[:, 0] < 13) & (np.abs(xy[:, 1]) < 1)
    pts = np.concatenate([np.column_stack([xy[~hidden], road[~hidden]]), van])
    grid = estimate_ground(pts, GroundConfig())
    truth = 0.05 * 10.5
    assert abs(grid.height_at(np.array([[10.5, 0.0]]))[0] - truth) < 0.08
    assert estimate_ground(np.zeros((0, 3)), GroundConfig()) is None


def test_the_per_cell_height_quantile_is_numpys_lower_quantile_of_each_cell() -> None:
    from cm3d_pipeline.labeling.ground import _cell_quantile

    rng = np.random.default_rng(5)
    cell = rng.integers(0, 50, 2000)
    z = np.round(rng.normal(0.0, 1.5, 2000), 2)  # rounded: ties within a cell
    got = _cell_quantile(cell, z, 0.1, 60)
    want = np.array([np.quantile(z[cell == c], 0.1, method="lower") if np.any(cell == c) else np.nan for c in range(60)])
    np.testing.assert_array_equal(got, want)
    assert np.isnan(got[50:]).all()


def test_ground_aware_bottoms_and_the_paper_lowest_point(frame_data) -> None:
    frame, masks, points, geometry, lanes = frame_data
    gt = frame.annotations
    errors = {}
    for name, ground in (("grid", CONFIG.ground), ("lowest", None)):
        boxes = lift_frame(masks, points, geometry, lanes, PRIORS, CONFIG.lift, ground=ground).boxes
        j, ok = _match(boxes, gt)
        bottom = boxes.column("z").to_numpy() - boxes.column("height").to_numpy() / 2
        gt_bottom = gt.column("z").to_numpy() - gt.column("height").to_numpy() / 2
        errors[name] = np.abs(bottom - gt_bottom[j])[ok]
    assert np.median(errors["grid"]) < 0.03 and np.percentile(errors["grid"], 90) < 0.2
    assert len(errors["grid"]) >= 15


def test_compensated_points_of_moving_objects_land_inside_their_keyframe_boxes(frame_data) -> None:
    frame, _, points, geometry, _ = frame_data
    pts = lidar_to_global(points, geometry.T_global_from_lidar)
    lag = points[:, 4].astype(np.float64)
    centre, lwh, yaw, velocity = _gt_arrays(frame.annotations)
    speed = np.hypot(velocity[:, 0], velocity[:, 1])
    classes = frame.annotations.column("class").to_pylist()
    now_in = points_in_boxes(pts, centre, lwh, yaw) & (lag == 0)[None] & (pts[:, 2] > 0.2)[None]
    checked = good = 0
    before = []
    for b in np.flatnonzero(speed > 2.0):
        if now_in[b].sum() < 30:
            continue
        window = (np.abs(pts[:, 0] - centre[b, 0]) < lwh[b, 0] / 2 + 6) & (np.abs(pts[:, 1] - centre[b, 1]) < lwh[b, 0] / 2 + 6)
        past = window & (lag > 0) & (pts[:, 2] > 0.2)
        motion = estimate_motion(pts[now_in[b], :2], pts[past, :2], lag[past], MotionConfig(),
                                 MotionConfig().max_speed_mps[classes[b]])
        checked += 1
        if not (motion.moving and np.hypot(*(motion.velocity - velocity[b])) < 1.0):
            continue
        # The object's own past points: where the object was at their sweep's time.
        past_pts = pts[past]
        was = centre[b, :2] - velocity[b] * lag[past][:, None]
        own = points_in_boxes(np.column_stack([past_pts[:, :2] - was + centre[b, :2], past_pts[:, 2]]),
                              centre[b][None], lwh[b][None] + 0.1, yaw[b:b + 1])[0]
        moved = past_pts[own].copy()
        moved[:, :2] = compensate(moved[:, :2], lag[past][own], motion.velocity)
        inside_after = points_in_boxes(moved, centre[b][None], lwh[b][None] + 0.2, yaw[b:b + 1])[0].mean()
        inside_before = points_in_boxes(past_pts[own], centre[b][None], lwh[b][None] + 0.2, yaw[b:b + 1])[0].mean()
        assert inside_after > 0.95 and inside_after >= inside_before
        before.append(inside_before)
        good += 1
    assert checked >= 3 and good >= checked - 2  # a sparse object can match something else
    assert min(before) < 0.8  # uncompensated, a fast object's past points fall outside its keyframe box


def test_lifted_boxes_carry_velocities_and_static_ones_stay_still(frame_data) -> None:
    frame, masks, points, geometry, lanes = frame_data
    boxes = lift_frame(masks, points, geometry, lanes, PRIORS, CONFIG.lift, ground=CONFIG.ground, motion=CONFIG.motion).boxes
    gt = frame.annotations
    j, ok = _match(boxes, gt)
    _, _, _, velocity = _gt_arrays(gt)
    est = np.stack([boxes.column("vx").to_numpy(), boxes.column("vy").to_numpy()], 1)
    err = np.hypot(*(est - velocity[j]).T)
    moving = ok & (np.hypot(*velocity[j].T) > 2.0) & (boxes.column("num_points").to_numpy() >= 100)
    static = ok & (np.hypot(*velocity[j].T) < 0.05)
    assert moving.sum() >= 3 and np.median(err[moving]) < 0.7
    assert np.median(err[moving]) < 0.3 * np.median(np.hypot(*velocity[j][moving].T))  # far better than zero velocity
    assert np.mean(np.hypot(*est[static].T) == 0) >= 0.9
    attrs = np.array(boxes.column("attribute").to_pylist())
    assert "vehicle.moving" in set(attrs[moving])
    off = lift_frame(masks, points, geometry, lanes, PRIORS, CONFIG.lift, ground=CONFIG.ground,
                     motion=MotionConfig(enabled=False)).boxes
    assert not np.any(off.column("vx").to_numpy())


def _car_faces(centre: np.ndarray, rng: np.random.Generator, l: float = 4.5, w: float = 1.9) -> np.ndarray:
    """(75, 3) points on the rear and one side of a car along x at centre (what a sensor sees), 1 m up."""
    rear = np.column_stack([np.full(25, -l / 2), np.linspace(-w / 2, w / 2, 25)])
    side = np.column_stack([np.linspace(-l / 2, l / 2, 50), np.full(50, -w / 2)])
    xy = centre[:2] + np.concatenate([rear, side]) + rng.normal(0, 0.02, (75, 2))
    return np.column_stack([xy, np.ones(75)])


def test_a_match_beyond_the_plausible_speed_or_sideways_leaves_the_object_static(frame_data) -> None:
    """A match outside the class's speed disc, or across a vehicle's length, is a neighbour, not its motion."""
    rng = np.random.default_rng(3)
    car = _car_faces(np.zeros(3), rng)[:, :2]
    lag = np.full(len(car), 0.1)
    config = MotionConfig()
    along = estimate_motion(car, car - [10.0, 10.0] * lag[:, None], lag, config, 20.0)  # 14 m/s: within the disc
    assert along.moving and np.hypot(*(along.velocity - [10.0, 10.0])) < 1.0
    corner = estimate_motion(car, car - [15.0, 15.0] * lag[:, None], lag, config, 20.0)  # 21 m/s: in the square's corner
    assert not corner.moving and not corner.velocity.any()

    _, _, _, geometry, _ = frame_data
    now = _car_faces(np.r_[geometry.ego_xy + [15.0, 0.0], 0.0], rng)

    def lifted_velocity(v: tuple[float, float]) -> np.ndarray:
        past = now.copy()
        past[:, :2] -= np.asarray(v) * 0.1
        pts = np.concatenate([now, past])
        time_lag = np.r_[np.zeros(len(now)), np.full(len(past), 0.1)]
        boxes = cuboids_from_point_groups(pts, [np.arange(len(pts))], ["car"], np.ones(1), geometry, None, PRIORS,
                                          CONFIG.lift, time_lag=time_lag, motion=CONFIG.motion)
        return np.array([boxes.column("vx")[0].as_py(), boxes.column("vy")[0].as_py()])

    assert np.hypot(*(lifted_velocity((8.0, 0.0)) - [8.0, 0.0])) < 1.0  # along its length: driving
    assert not lifted_velocity((0.0, 8.0)).any()  # across its length: a match with a neighbour


def test_lshape_fit_recovers_yaw_centre_and_length_axis() -> None:
    yaw, centre, l, w = 0.6, np.array([20.0, 5.0]), 4.5, 1.9
    axes = np.array([[np.cos(yaw), np.sin(yaw)], [-np.sin(yaw), np.cos(yaw)]])
    rng = np.random.default_rng(1)
    rear = np.column_stack([np.full(25, -l / 2), np.linspace(-w / 2, w / 2, 25)])  # the faces a sensor at the origin sees
    side = np.column_stack([np.linspace(-l / 2, l / 2, 50), np.full(50, -w / 2)])
    local = np.concatenate([rear, side]) + rng.normal(0, 0.02, (75, 2))
    xy = centre + local @ axes
    fit = lshape_axes(xy)
    assert abs(wrap_angle(4 * (fit.yaw_rad - yaw))) / 4 < np.deg2rad(2)
    heading = choose_heading(fit, l, w, reference_yaw_rad=0.0)
    assert abs(wrap_angle(heading - yaw)) < np.deg2rad(2)  # the long axis, facing the reference side
    assert abs(wrap_angle(choose_heading(fit, l, w, reference_yaw_rad=np.pi) - yaw - np.pi)) < np.deg2rad(2)
    est = anchored_centre(xy, heading, l, w, ego_xy=np.zeros(2))
    assert np.hypot(*(est - centre)) < 0.1
    rear_only = centre + (rear + rng.normal(0, 0.02, rear.shape)) @ axes  # only the rear face: the reference decides
    assert abs(wrap_angle(choose_heading(lshape_axes(rear_only), l, w, reference_yaw_rad=0.5) - yaw)) < np.deg2rad(5)


def test_headings_without_a_map_come_from_the_points(frame_data) -> None:
    frame, masks, points, geometry, _ = frame_data
    gt = frame.annotations
    errs = {}
    for name, lift in (("fit", CONFIG.lift), ("fixed", CONFIG.lift.__class__(heading_fit=False, centre_fit=False))):
        boxes = lift_frame(masks, points, geometry, None, PRIORS, lift, ground=CONFIG.ground, motion=CONFIG.motion).boxes
        cars = np.array(boxes.column("class").to_pylist()) == "car"
        j, ok = _match(boxes, gt)
        err = np.abs(wrap_angle(boxes.column("yaw").to_numpy() - gt.column("yaw").to_numpy()[j]))
        errs[name] = err[cars & ok]
        if name == "fit":
            sources = set(np.array(boxes.column("heading_source").to_pylist())[cars])
            # Cars with fewer than 3 points near their medoid keep the fixed heading.
            assert sources <= {"lshape", "lshape_motion", "motion", "fixed_no_lane"} and "lshape" in sources
    assert len(errs["fit"]) >= 5
    assert np.median(errs["fit"]) < np.deg2rad(10) < np.median(errs["fixed"])


def test_a_lidar_proposal_recovers_a_vehicle_whose_2d_box_was_removed(frame_data) -> None:
    frame, masks, points, geometry, lanes = frame_data
    gt = frame.annotations
    centre, _, _, _ = _gt_arrays(gt)
    lidar = bev_boxes(points, geometry.T_global_from_lidar, CONFIG.bev, scene=frame.scene, frame=frame.index).boxes
    d = np.hypot(lidar.column("x").to_numpy()[:, None] - centre[None, :, 0], lidar.column("y").to_numpy()[:, None] - centre[None, :, 1])
    vehicles = np.isin(np.array(gt.column("class").to_pylist()), VEHICLES)
    recovered = 0
    for g in np.flatnonzero(vehicles & (d.min(axis=0) < 1.0)):  # vehicles the LiDAR-only stage sees within 1 m
        target = gt.column("track_id")[int(g)].as_py()
        kept = masks.filter(pc.not_equal(masks.column("prompt"), target))  # the 2D detector missed it
        cm3d = lift_frame(kept, points, geometry, lanes, PRIORS, CONFIG.lift, ground=CONFIG.ground, motion=CONFIG.motion).boxes
        pairs, _ = match_bev(cm3d, lidar, CONFIG.fusion.match_iou)
        if int(np.argmin(d[:, g])) in set(pairs[:, 1]):
            continue  # another camera box overlaps its LiDAR box: fusion explains it, no proposal
        fused = fuse_boxes(cm3d, lidar, ScoreCalibration(), CONFIG.fusion, PRIORS).boxes
        near = np.hypot(fused.column("x").to_numpy() - centre[g, 0], fused.column("y").to_numpy() - centre[g, 1]) < 1.0
        rows = fused.filter(pa.array(near)).to_pylist()
        # Classed by the nearest shape prior: the offline BEV rectangles run large, so any vehicle class.
        assert any(r["source"] == "lidar_proposal" and r["class"] in VEHICLES for r in rows), target
        paper = fuse_boxes(cm3d, lidar, ScoreCalibration(), CONFIG.fusion.__class__(keep_unmatched_lidar=False)).boxes
        assert not np.any(np.hypot(paper.column("x").to_numpy() - centre[g, 0], paper.column("y").to_numpy() - centre[g, 1]) < 1.0)
        recovered += 1
    assert recovered >= 1


def test_ablation_rows_add_each_switch_beyond_the_paper() -> None:
    rows = ablation_configs()
    names = list(rows)
    assert names[:7] == ["baseline", "+prompts", "+accumulation", "+erosion", "+compensation", "+nms", "+late_fusion"]
    assert names[7:] == ["+ground", "+motion", "+heading_fit", "+centre_fit", "+box_depth", "+lidar_proposals", "+tracks",
                         "+static_boxes", "+traffic_facing", "+persistence", "+track_score"]
    paper = rows["+late_fusion"]
    assert not (paper.ground.enabled or paper.motion.enabled or paper.lift.heading_fit or paper.lift.centre_fit
                or paper.lift.box_depth or paper.fusion.keep_unmatched_lidar or paper.tracks.enabled
                or paper.tracks.static_boxes or paper.tracks.traffic_facing or paper.tracks.persistence
                or paper.tracks.track_score)
    assert rows["+track_score"] == LabelingConfig()  # the last row is the defaults


def test_the_new_switches_enter_the_provenance_of_the_stages_that_read_them(tmp_path: Path) -> None:
    from assets.provenance import stage_provenance
    from resources.labeling import LabelingSettings
    from resources.models import Segmenter

    def digest(asset: str, overrides: dict, segmenter: Segmenter | None = None) -> str:
        return stage_provenance(asset, {"labeling": LabelingSettings.from_overrides(overrides), "segmenter": segmenter or Segmenter()})

    for switch in ("ground.enabled", "motion.enabled", "lift.heading_fit", "lift.centre_fit"):
        assert digest("frame_cuboids", {switch: False}) != digest("frame_cuboids", {})  # relabel_schedule sees the change
        assert digest("nms_cuboids", {switch: False}) == digest("nms_cuboids", {})
    assert digest("fused_pseudo_labels", {"fusion.keep_unmatched_lidar": False}) != digest("fused_pseudo_labels", {})
    assert digest("fused_pseudo_labels", {"lift.shape_priors": "dataset_mean"}) != digest("fused_pseudo_labels", {})
    # bev_boxes depends on the SAM weights only with the SAM3D backend.
    a, b = tmp_path / "sam-a", tmp_path / "sam-b"
    a.mkdir(), b.mkdir()
    (b / "config.json").write_text("{}")
    sam = {"bev.backend": "sam"}
    assert digest("bev_boxes", sam, Segmenter(backend="sam", weights=str(a))) != digest("bev_boxes", sam, Segmenter(backend="sam", weights=str(b)))
    assert digest("bev_boxes", {}, Segmenter(backend="sam", weights=str(a))) == digest("bev_boxes", {}, Segmenter())
