"""Global augmentation of a training frame: flips, rotation, scaling, translation (in that order).

Points (N, 5) [x, y, z, intensity, time lag] and boxes (M, 9) [x, y, z, length, width, height,
yaw, vx, vy] move together, in the keyframe LiDAR frame; headings and velocities follow.
Each draw comes from the generator passed in, so a frame's augmentation depends only on the
(seed, epoch, frame) that seeded it, whatever process or worker runs it.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.training.config import AugmentConfig


def flip_frame(points: NDArray, boxes: NDArray, *, across_x: bool, across_y: bool) -> tuple[NDArray, NDArray]:
    """Mirror across the x axis (y -> -y) and/or the y axis (x -> -x)."""
    points, boxes = points.copy(), boxes.copy()
    if across_x:
        points[:, 1] *= -1
        boxes[:, 1] *= -1
        boxes[:, 6] *= -1
        boxes[:, 8] *= -1
    if across_y:
        points[:, 0] *= -1
        boxes[:, 0] *= -1
        boxes[:, 6] = np.pi - boxes[:, 6]
        boxes[:, 7] *= -1
    return points, boxes


def rotate_frame(points: NDArray, boxes: NDArray, angle_rad: float) -> tuple[NDArray, NDArray]:
    """Rotate about +z by angle_rad."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    R = np.array([[c, -s], [s, c]], dtype=np.float64)
    points, boxes = points.copy(), boxes.copy()
    points[:, :2] = (points[:, :2].astype(np.float64) @ R.T).astype(points.dtype)
    boxes[:, :2] = (boxes[:, :2].astype(np.float64) @ R.T).astype(boxes.dtype)
    boxes[:, 7:9] = (boxes[:, 7:9].astype(np.float64) @ R.T).astype(boxes.dtype)
    boxes[:, 6] += angle_rad
    return points, boxes


def scale_frame(points: NDArray, boxes: NDArray, factor: float) -> tuple[NDArray, NDArray]:
    """Scale positions, sizes and velocities by `factor` about the sensor."""
    points, boxes = points.copy(), boxes.copy()
    points[:, :3] *= factor
    boxes[:, :6] *= factor
    boxes[:, 7:9] *= factor
    return points, boxes


def translate_frame(points: NDArray, boxes: NDArray, offset_m: NDArray) -> tuple[NDArray, NDArray]:
    """Shift positions by a (3,) offset."""
    points, boxes = points.copy(), boxes.copy()
    points[:, :3] += np.asarray(offset_m, dtype=points.dtype)
    boxes[:, :3] += np.asarray(offset_m, dtype=boxes.dtype)
    return points, boxes


def augment_frame(points: NDArray, boxes: NDArray, rng: np.random.Generator, config: AugmentConfig) -> tuple[NDArray, NDArray]:
    """Apply the switched-on global transforms with parameters drawn from `rng`."""
    # draw every parameter whether or not it is used, so switching one off leaves the others' draws unchanged
    flip_x, flip_y = rng.random() < 0.5, rng.random() < 0.5
    angle = rng.uniform(-config.rotate_rad, config.rotate_rad)
    factor = rng.uniform(*config.scale_range)
    offset = rng.normal(0.0, 1.0, 3) * config.translate_std_m
    points, boxes = flip_frame(points, boxes, across_x=config.flip_x and flip_x, across_y=config.flip_y and flip_y)
    if config.rotate_rad > 0:
        points, boxes = rotate_frame(points, boxes, angle)
    if config.scale_range != (1.0, 1.0):
        points, boxes = scale_frame(points, boxes, factor)
    if config.translate_std_m > 0:
        points, boxes = translate_frame(points, boxes, offset)
    boxes[:, 6] = np.arctan2(np.sin(boxes[:, 6]), np.cos(boxes[:, 6]))
    return points, boxes
