"""Lifting masks to cuboids: compensation formula, error bounds on a synthetic scene, bad input.

Error bound (exact masks, exact synthetic geometry): every masked point lies on the surface of
its object's box (up to range noise, 3 sigma <= 0.05 m here) and the medoid is one of these
points, so the uncompensated centre lies in the box footprint: e_seed <= sqrt(l^2 + w^2) / 2,
the half-diagonal of the visible object's true footprint. Compensation moves the centre by
d <= sqrt(l_p^2 + w_p^2) / 2 of the prior box, so e_comp <= (sqrt(l^2 + w^2) + sqrt(l_p^2 + w_p^2)) / 2.
For a box seen squarely from behind (theta = alpha), the medoid lies on the rear face, l / 2 from
the centre along the ray; compensation with the prior moves it l_p / 2 further: error |l - l_p| / 2
plus the medoid's lateral offset, so compensation must reduce the error there (and w / 2 from the side).
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from cm3d_pipeline.geometry import wrap_angle
from cm3d_pipeline.labeling.accumulate import accumulate_sweeps
from cm3d_pipeline.labeling.config import LiftConfig
from cm3d_pipeline.labeling.lanes import LaneIndex
from cm3d_pipeline.labeling.lifting import (FrameGeometry, compensate_centres, compensation_distance,
                                            cuboids_from_point_groups, lift_frame)
from cm3d_pipeline.labeling.priors import load_shape_priors
from cm3d_pipeline.labeling.records import MASK_SCHEMA
from cm3d_pipeline.sensors.reader import SceneLog
from cm3d_pipeline.sensors.records import Lane
from tests.labeling3d._helpers import exact_masks

PRIORS = load_shape_priors("llm")
NOISE_M = 0.05
# Exact instance masks come straight from the instance image, not from a 2D segmenter that
# already eroded them, so lifting erodes them itself (whatever LiftConfig's default).
# The paper's lifting (medoid push, lane or fixed headings); the fits beyond it: test_label_quality.py.
EXACT = LiftConfig(erode_masks=True, heading_fit=False, centre_fit=False)
NO_COMP = LiftConfig(erode_masks=True, compensate_medoid=False, heading_fit=False, centre_fit=False)


def test_compensation_distance_is_not_swapped() -> None:
    lwh = np.array([[4.5, 1.8, 1.4]] * 3)
    d = compensation_distance(lwh, np.array([0.3, 0.3 + np.pi / 2, 0.3 + np.pi]), np.array([0.3, 0.3, 0.3]))
    np.testing.assert_allclose(d, [2.25, 0.9, 2.25])  # behind: l/2 (the reference code moves 0.9 m)
    diag = compensation_distance(lwh[:1], np.array([0.0]), np.array([np.arctan2(1.8, 4.5)]))
    np.testing.assert_allclose(diag, [np.hypot(4.5, 1.8) / 2])


def test_compensation_recovers_centre_of_car_seen_from_behind() -> None:
    # Points on the rear face of a 4.5 x 1.8 car 20 m ahead along yaw 0.7, ego at (3, -2).
    ego, yaw = np.array([3.0, -2.0]), 0.7
    direction = np.array([np.cos(yaw), np.sin(yaw)])
    centre = ego + 20 * direction
    lateral = np.linspace(-0.9, 0.9, 19)[:, None] * np.array([-np.sin(yaw), np.cos(yaw)])
    rear = centre - 2.25 * direction + lateral
    seed = rear[9]
    out = compensate_centres(seed[None], np.array([[4.5, 1.8, 1.4]]), np.array([yaw]), ego)
    np.testing.assert_allclose(out[0], centre, atol=1e-9)


@pytest.fixture(scope="module")
def lifted(frame_data):
    """Keyframe 1 lifted with and without compensation, plus its GT and masks."""
    frame, masks, points, geometry, index = frame_data
    on = lift_frame(masks, points, geometry, index, PRIORS, EXACT)
    off = lift_frame(masks, points, geometry, index, PRIORS, NO_COMP)
    single = lift_frame(masks, points[points[:, 4] == 0], geometry, index, PRIORS, NO_COMP)
    return frame, masks, geometry, on, off, single


def _errors(frame, masks: pa.Table, result) -> dict[str, np.ndarray]:
    gt = frame.annotations
    row_of = {t: i for i, t in enumerate(gt.column("track_id").to_pylist())}
    tracks = [masks.column("prompt")[int(r)].as_py() for r in result.mask_rows]
    g = np.array([row_of[t] for t in tracks])
    col = lambda t, c, idx=None: t.column(c).to_numpy() if idx is None else t.column(c).to_numpy()[idx]  # noqa: E731
    dxy = np.hypot(col(result.boxes, "x") - col(gt, "x", g), col(result.boxes, "y") - col(gt, "y", g))
    return {"err": dxy, "gt": g, "half_diag": np.hypot(col(gt, "length", g), col(gt, "width", g)) / 2}


def test_uncompensated_centre_lies_in_the_true_footprint(lifted) -> None:
    frame, masks, _, _, off, single = lifted
    e = _errors(frame, masks, single)  # keyframe sweep only: every object, moving or not
    assert len(e["err"]) >= 15
    assert np.all(e["err"] <= e["half_diag"] + NOISE_M)
    # With 3 sweeps a moving object smears (0.2 s x speed), so the bound holds for static ones.
    e3 = _errors(frame, masks, off)
    gt = frame.annotations
    speed = np.hypot(gt.column("vx").to_numpy(), gt.column("vy").to_numpy())[e3["gt"]]
    static = speed < 0.05
    assert static.sum() >= 10 and np.all(e3["err"][static] <= e3["half_diag"][static] + NOISE_M)
    assert not np.any(np.isnan(off.boxes.column("x").to_numpy()))


def test_compensated_error_bound(lifted) -> None:
    frame, masks, _, on, _, _ = lifted
    e_on = _errors(frame, masks, on)
    lwh = np.stack([on.boxes.column(c).to_numpy() for c in ("length", "width")], 1)
    bound = e_on["half_diag"] + np.hypot(lwh[:, 0], lwh[:, 1]) / 2 + NOISE_M
    gt = frame.annotations
    static = np.hypot(gt.column("vx").to_numpy(), gt.column("vy").to_numpy())[e_on["gt"]] < 0.05
    assert np.all(e_on["err"][static] <= bound[static])


def test_compensation_moves_cars_seen_from_behind_and_side_toward_the_truth(synth_log: Path) -> None:
    """Both keyframes, keyframe sweep only (no motion smear), cars with a lane heading."""
    rows = []  # (error with, error without, angle between heading and ray in [0, 90] deg)
    with SceneLog(synth_log) as log:
        index = LaneIndex.build(log.lanes)
        for k in range(log.num_keyframes):
            frame = log.keyframe(k)
            masks = exact_masks(log, frame)
            points = accumulate_sweeps(log.sweeps(k, 1), frame.T_ego_from_lidar)
            geometry = FrameGeometry.from_keyframe(frame)
            on = lift_frame(masks, points, geometry, index, PRIORS, EXACT)
            off = lift_frame(masks, points, geometry, index, PRIORS, NO_COMP)
            a, b = _errors(frame, masks, on), _errors(frame, masks, off)
            gt = frame.annotations
            gyaw = gt.column("yaw").to_numpy()[a["gt"]]
            ray = np.stack([gt.column("x").to_numpy()[a["gt"]], gt.column("y").to_numpy()[a["gt"]]], 1) - geometry.ego_xy
            rel = np.degrees(np.abs(wrap_angle(2 * (gyaw - np.arctan2(ray[:, 1], ray[:, 0])))) / 2)
            car = (np.array(on.boxes.column("class").to_pylist()) == "car") & (
                np.array(on.boxes.column("heading_source").to_pylist()) == "lane")
            rows += list(zip(a["err"][car], b["err"][car], rel[car]))
    e_on, e_off, rel = np.array(rows).T
    behind, side = rel < 25, rel > 65
    assert behind.sum() >= 4 and side.sum() >= 2
    for sel in (behind, side):
        assert np.median(e_on[sel]) < np.median(e_off[sel])
    assert np.mean(e_on < e_off) >= 0.7
    assert np.median(e_on[behind]) < 0.5 * np.median(e_off[behind])


def test_lane_headings_agree_with_gt_mod_180(lifted) -> None:
    frame, masks, _, on, _, _ = lifted
    e = _errors(frame, masks, on)
    lane = np.array(on.boxes.column("heading_source").to_pylist()) == "lane"
    gyaw = frame.annotations.column("yaw").to_numpy()[e["gt"]]
    err = np.abs(wrap_angle(2 * (on.boxes.column("yaw").to_numpy() - gyaw))) / 2
    assert lane.sum() >= 5 and np.degrees(np.median(err[lane])) < 5.0
    fixed = [s for s, c in zip(on.boxes.column("heading_source").to_pylist(), on.boxes.column("class").to_pylist())
             if c in ("pedestrian", "traffic_cone", "bicycle", "motorcycle")]
    assert set(fixed) <= {"fixed_class"}


def test_box_z_is_the_box_centre(lifted) -> None:
    frame, masks, _, on, _, _ = lifted
    e = _errors(frame, masks, on)
    z_gt = frame.annotations.column("z").to_numpy()[e["gt"]]
    h_gt = frame.annotations.column("height").to_numpy()[e["gt"]]
    h = on.boxes.column("height").to_numpy()
    bottom_err = (on.boxes.column("z").to_numpy() - h / 2) - (z_gt - h_gt / 2)
    assert np.median(np.abs(bottom_err)) < 0.3  # the lowest eroded-mask point sits near the bottom


def test_every_box_records_its_provenance(lifted) -> None:
    _, masks, _, on, _, _ = lifted
    assert on.boxes.num_rows + sum(on.reasons.values()) == masks.num_rows
    assert np.all(on.boxes.column("num_points").to_numpy() >= 1)
    assert Counter(on.boxes.column("heading_source").to_pylist()) == on.heading_sources
    assert set(on.boxes.column("source").to_pylist()) == {"cm3d"}


def _one_mask(frame, camera: str, pixels: list[tuple[int, int]]) -> pa.Table:
    from cm3d_pipeline.labeling.records import encode_rle
    info = frame.cameras[camera]
    mask = np.zeros((info.height, info.width), bool)
    for u, v in pixels:
        mask[v, u] = True
    row = dict(scene=frame.scene, frame=frame.index, camera=camera, image_width=info.width, image_height=info.height,
               x1=0.0, y1=0.0, x2=1.0, y2=1.0, score=0.5, prompt="car", source="test", segmenter="test",
               mask_rle=encode_rle(mask).tolist(), mask_area=int(mask.sum()))
    row["class"] = "car"
    return pa.table({k: [row[k]] for k in MASK_SCHEMA.names}, schema=MASK_SCHEMA)


def test_bad_inputs_give_empty_or_valid_boxes_with_reasons(lifted) -> None:
    frame, masks, geometry, _, _, _ = lifted
    cfg = LiftConfig(erode_masks=False)
    no_pts = lift_frame(masks, np.zeros((0, 5), np.float32), geometry, None, PRIORS, cfg)
    assert no_pts.boxes.num_rows == 0 and no_pts.reasons["no_lidar_points"] == 1
    empty = lift_frame(MASK_SCHEMA.empty_table(), np.zeros((10, 5), np.float32), geometry, None, PRIORS, cfg)
    assert empty.boxes.num_rows == 0 and empty.reasons["no_masks"] == 1
    # A one-pixel mask in the sky: no point projects into it.
    sky = lift_frame(_one_mask(frame, "CAM_FRONT", [(5, 2)]), np.array([[10, 0, 0, 1, 0]], np.float32), geometry, None, PRIORS, cfg)
    assert sky.boxes.num_rows == 0 and sky.reasons["no_points_in_any_mask"] == 1 and sky.reasons["no_points"] == 1


def test_single_point_mask_and_scenes_outside_every_lane(lifted) -> None:
    frame, _, geometry, _, _, _ = lifted
    point = np.array([[100.0, 200.0, 0.5]])
    far_lane = Lane("far", "lane", np.array([[5000.0, 0, 0], [5010.0, 0, 0]]))
    for index, source in ((None, "fixed_no_lane"), (LaneIndex.build([]), "fixed_no_lane"),
                          (LaneIndex.build([far_lane]), "fixed_far_from_lane")):
        boxes = cuboids_from_point_groups(point, [np.array([0])], ["car"], np.array([0.4]), geometry, index, PRIORS, LiftConfig())
        assert boxes.num_rows == 1 and boxes.column("heading_source").to_pylist() == [source]
        assert boxes.column("num_points").to_pylist() == [1]
        values = np.array([boxes.column(c).to_numpy() for c in ("x", "y", "z", "yaw")])
        assert np.all(np.isfinite(values))
    disabled = cuboids_from_point_groups(point, [np.array([0])], ["car"], np.array([0.4]), geometry, LaneIndex.build([far_lane]),
                                         PRIORS, LiftConfig(lane_heading=False))
    assert disabled.column("heading_source").to_pylist() == ["fixed_disabled"]


def test_masks_at_a_smaller_image_size_select_the_same_points(lifted) -> None:
    import cv2
    from cm3d_pipeline.labeling.records import decode_rle, encode_rle
    frame, masks, geometry, _, _, _ = lifted
    row = int(np.argmax(masks.column("mask_area").to_numpy()))
    one = masks.slice(row, 1)
    h, w = one.column("image_height")[0].as_py(), one.column("image_width")[0].as_py()
    full = decode_rle(np.asarray(one.column("mask_rle")[0].as_py()), h, w)
    small = cv2.resize(full.astype(np.uint8), (w // 2, h // 2), interpolation=cv2.INTER_NEAREST).astype(bool)
    scaled = one.set_column(one.schema.get_field_index("mask_rle"), "mask_rle", pa.array([encode_rle(small).tolist()], pa.list_(pa.int32())))
    scaled = scaled.set_column(scaled.schema.get_field_index("image_width"), "image_width", pa.array([w // 2], pa.int32()))
    scaled = scaled.set_column(scaled.schema.get_field_index("image_height"), "image_height", pa.array([h // 2], pa.int32()))
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.uniform(-40, 40, (20000, 2)), rng.uniform(-1.5, 2, (20000, 1)), np.ones((20000, 2))], 1)
    cfg = LiftConfig(erode_masks=False)
    a = lift_frame(one, pts.astype(np.float32), geometry, None, PRIORS, cfg).boxes
    b = lift_frame(scaled, pts.astype(np.float32), geometry, None, PRIORS, cfg).boxes
    assert a.num_rows == b.num_rows == 1
    assert abs(a.column("num_points")[0].as_py() - b.column("num_points")[0].as_py()) <= 0.2 * a.column("num_points")[0].as_py()


def test_frame_geometry_from_the_poses_alone_equals_the_full_keyframe_read(synth_log: Path, nusc_sample_dir: Path,
                                                                           tmp_path: Path) -> None:
    from cm3d_pipeline.importers.nusc_sample import import_nusc_sample
    from cm3d_pipeline.errors import SensorLogError

    real = Path(import_nusc_sample(nusc_sample_dir, tmp_path)[0].path)  # cameras at their own times
    for path in (synth_log, real):
        with SceneLog(path) as log:
            for k in range(log.num_keyframes):
                full, light = FrameGeometry.from_keyframe(log.keyframe(k)), FrameGeometry.from_log(log, k)
                assert (light.scene, light.frame, light.timestamp_ns, light.ego_yaw_rad) == (full.scene, full.frame, full.timestamp_ns, full.ego_yaw_rad)
                np.testing.assert_array_equal(light.T_global_from_lidar, full.T_global_from_lidar)
                assert light.T_global_from_ego_at_camera.keys() == full.T_global_from_ego_at_camera.keys()
                for cam, T in full.T_global_from_ego_at_camera.items():
                    np.testing.assert_array_equal(light.T_global_from_ego_at_camera[cam], T)
                assert light.cameras == full.cameras
            with pytest.raises(SensorLogError, match="does not exist"):
                log.keyframe_poses(log.num_keyframes)
