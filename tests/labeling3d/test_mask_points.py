"""Masks to point groups: the fast path (depth-culled projection, RLE lookups, erosion as a
window test on the runs) gives exactly the groups of the straightforward reference (all points
projected, every mask decoded to a full image and eroded with cv2)."""

from __future__ import annotations

import cv2
import numpy as np
import pyarrow as pa
import pytest

from cm3d_pipeline.labeling.config import LiftConfig
from cm3d_pipeline.labeling.mask_points import (mask_point_groups, mask_point_groups_full_decode, rle_ends,
                                                visible_pixels)
from cm3d_pipeline.labeling.records import MASK_SCHEMA, encode_rle
from cm3d_pipeline.projection import points_to_pixels
from cm3d_pipeline.sensors.records import CameraInfo

W, H = 320, 180
# Optical frame (x right, y down, z forward) of a camera looking along ego +x, or +y.
R_FORWARD = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])


def _camera(name: str, yaw: float) -> CameraInfo:
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ R_FORWARD
    T[:3, 3] = [1.2, 0.1, 1.6]
    K = np.array([[250.0, 0, W / 2 + 0.3], [0, 250.0, H / 2 - 0.2], [0, 0, 1]])
    return CameraInfo(name, W, H, K, T)


CAMERAS = {"CAM_A": _camera("CAM_A", 0.0), "CAM_B": _camera("CAM_B", 1.2)}
POSE = np.eye(4)
POSE[:3, :3] = np.array([[np.cos(0.4), -np.sin(0.4), 0], [np.sin(0.4), np.cos(0.4), 0], [0, 0, 1]])
POSE[:3, 3] = [1834.25, -912.5, 3.0]  # large global coordinates, as in nuScenes
POSES = {name: POSE for name in CAMERAS}


def _points(rng: np.random.Generator, n: int) -> np.ndarray:
    """Global points whose pixels cover each camera densely (some on exact pixel corners and
    the image border), plus points behind the cameras and near the depth threshold."""
    out = []
    for info in CAMERAS.values():
        uv = rng.uniform([-5, -5], [W + 5, H + 5], (n, 2))
        uv[: n // 10] = np.round(uv[: n // 10])  # integer pixel positions
        depth = np.concatenate([rng.uniform(0.5, 60.0, n - n // 10), rng.uniform(2.29, 2.31, n // 10)])
        rng.shuffle(depth)
        cam = np.linalg.solve(info.K, np.concatenate([uv, np.ones((n, 1))], 1).T).T * depth[:, None]
        cam[: n // 20] *= -1  # behind the camera
        T = POSE @ info.T_ego_from_camera
        out.append(cam @ T[:3, :3].T + T[:3, 3])
    pts = np.concatenate(out)
    return pts[rng.permutation(len(pts))]


def _masks(rng: np.random.Generator, h: int, w: int) -> list[np.ndarray]:
    """Blobs with holes, salt noise, rectangles touching each border and corner, the full image,
    an empty mask, one pixel at each corner, thin lines (vanish under erosion)."""
    masks = []
    for sigma, fill in ((6.0, 0.1), (3.0, 0.3), (12.0, 0.6)):
        noise = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), sigma)
        masks.append(noise > np.quantile(noise, 1 - fill))
    masks.append(rng.random((h, w)) < 0.7)
    for y0, y1, x0, x1 in ((0, h // 3, 0, w // 4), (h // 2, h, w // 2, w), (0, h, w - 3, w), (0, 2, 10, w - 10),
                           (h - 1, h, 0, w), (5, h - 5, 0, 1), (h // 4, h // 2, w // 4, w // 3)):
        m = np.zeros((h, w), bool)
        m[y0:y1, x0:x1] = True
        masks.append(m)
    masks.append(np.ones((h, w), bool))
    masks.append(np.zeros((h, w), bool))
    for y, x in ((0, 0), (h - 1, w - 1), (0, w - 1), (h - 1, 0)):
        m = np.zeros((h, w), bool)
        m[y, x] = True
        masks.append(m)
    line = np.zeros((h, w), bool)
    line[:, w // 2] = True
    line[h // 2, :] = True
    masks.append(line)
    return masks


def _table(rng: np.random.Generator) -> pa.Table:
    rows: dict[str, list] = {f.name: [] for f in MASK_SCHEMA}
    entries = [(cam, H, W) for cam in CAMERAS] + [("CAM_A", H // 2, W // 2), ("CAM_B", 77, 131)]  # masks at other sizes
    for cam, h, w in entries:
        for m in _masks(rng, h, w):
            values = dict(scene="s", frame=0, camera=cam, image_width=w, image_height=h, x1=0.0, y1=0.0, x2=1.0, y2=1.0,
                          score=0.5, prompt="p", source="test", segmenter="test", mask_rle=encode_rle(m).tolist(),
                          mask_area=int(m.sum()))
            values["class"] = "car"
            for k in rows:
                rows[k].append(values[k])
    values = {k: v[0] for k, v in rows.items()}
    values["camera"] = "CAM_MISSING"
    for k in rows:
        rows[k].append(values[k])
    table = pa.table(rows, schema=MASK_SCHEMA)
    half = table.num_rows // 2  # several chunks, and a slice with a non-zero offset
    return pa.concat_tables([table.slice(0, half), table.slice(half)])


def _same(a, b) -> None:
    assert a[1] == b[1]
    for g, r in zip(a[0], b[0]):
        assert (g is None) == (r is None)
        if g is not None:
            assert g.dtype == np.int64 and np.array_equal(g, r)


@pytest.mark.parametrize("config", [
    LiftConfig(erode_masks=False), LiftConfig(erode_masks=True), LiftConfig(erode_masks=True, erosion_kernel_px=5),
    LiftConfig(erode_masks=True, erosion_kernel_px=2), LiftConfig(erode_masks=True, erosion_kernel_px=4, erosion_iterations=2),
    LiftConfig(erode_masks=True, erosion_iterations=0), LiftConfig(erode_masks=True, erosion_kernel_px=1),
    LiftConfig(erode_masks=True, min_points=40, min_depth_m=0.0),
], ids=["off", "3x3", "5x5", "2x2", "4x4x2", "iter0", "1x1", "min_points"])
def test_fast_groups_equal_full_image_decode(config: LiftConfig) -> None:
    rng = np.random.default_rng(7)
    masks, points = _table(rng), _points(rng, 12000)
    fast = mask_point_groups(masks, points, CAMERAS, POSES, config)
    ref = mask_point_groups_full_decode(masks, points, CAMERAS, POSES, config)
    _same(fast, ref)
    assert "camera_missing" in ref[1] and "no_points" in ref[1]
    assert sum(g is not None for g in ref[0]) >= 10  # the comparison is not vacuous
    if config.min_points > 1:
        assert "too_few_points" in ref[1]
    sub = masks.slice(5, 9)
    _same(mask_point_groups(sub, points, CAMERAS, POSES, config), mask_point_groups_full_decode(sub, points, CAMERAS, POSES, config))


def test_culled_projection_is_bit_identical() -> None:
    points = _points(np.random.default_rng(3), 20000)
    for name, info in CAMERAS.items():
        for min_depth in (0.0, 2.3):
            uv, _, vis = points_to_pixels(points, info, POSE, min_depth_m=min_depth)
            idx, uv_fast = visible_pixels(points, info, POSE, min_depth)
            assert np.array_equal(idx, np.flatnonzero(vis))
            assert np.array_equal(uv_fast, uv[vis])


def test_bad_rle_is_rejected() -> None:
    with pytest.raises(ValueError, match="sum to"):
        rle_ends(np.array([3, 4]), 2, 5)
    one = _table(np.random.default_rng(0)).slice(0, 1)
    bad = one.set_column(one.schema.get_field_index("mask_rle"), "mask_rle", pa.array([[1, 2, 3]], pa.list_(pa.int32())))
    with pytest.raises(ValueError, match="sum to"):
        mask_point_groups(bad, _points(np.random.default_rng(0), 100), CAMERAS, POSES, LiftConfig())
