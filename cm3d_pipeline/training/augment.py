"""Global augmentation of a training frame: flips, rotation, scaling, translation (in that order).

Points (N, 5) [x, y, z, intensity, time lag] and boxes (M, 9) [x, y, z, length, width, height,
yaw, vx, vy] move together, in the keyframe LiDAR frame; headings and velocities follow.
Each draw comes from the generator passed in, so a frame's augmentation depends only on the
(seed, epoch, frame) that seeded it, whatever process or worker runs it.
`augment_frame_with_matrix` also gives the transform as one (4, 4) matrix, for the camera
models, whose image features are moved by it (`CameraInputs.bev_aug`).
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
    points, boxes, _ = augment_frame_with_matrix(points, boxes, rng, config)
    return points, boxes


def augment_frame_with_matrix(points: NDArray, boxes: NDArray, rng: np.random.Generator,
                              config: AugmentConfig) -> tuple[NDArray, NDArray, NDArray]:
    """`augment_frame`, also returning the transform as a (4, 4) float64 matrix of the LiDAR frame.

    The points and boxes are exactly what `augment_frame` returns for the same generator state
    (the same operations in the same order; the matrix is built beside them from the same
    draws), so a LiDAR-only sample does not change. The matrix M maps an un-augmented point p
    (homogeneous, keyframe LiDAR frame) to its augmented place M @ p: the camera models get it as
    `CameraInputs.bev_aug`, so the camera features land where the augmented points and boxes are.
    M = translate @ scale @ rotate @ flip, identity for a switched-off transform.
    """
    # draw every parameter whether or not it is used, so switching one off leaves the others' draws unchanged
    flip_x, flip_y = rng.random() < 0.5, rng.random() < 0.5
    angle = rng.uniform(-config.rotate_rad, config.rotate_rad)
    factor = rng.uniform(*config.scale_range)
    offset = rng.normal(0.0, 1.0, 3) * config.translate_std_m
    across_x, across_y = bool(config.flip_x and flip_x), bool(config.flip_y and flip_y)
    matrix = np.diag([-1.0 if across_y else 1.0, -1.0 if across_x else 1.0, 1.0, 1.0])
    points, boxes = flip_frame(points, boxes, across_x=across_x, across_y=across_y)
    if config.rotate_rad > 0:
        points, boxes = rotate_frame(points, boxes, angle)
        c, s = np.cos(angle), np.sin(angle)
        rotation = np.eye(4)
        rotation[:2, :2] = [[c, -s], [s, c]]
        matrix = rotation @ matrix
    if config.scale_range != (1.0, 1.0):
        points, boxes = scale_frame(points, boxes, factor)
        matrix = np.diag([factor, factor, factor, 1.0]) @ matrix
    if config.translate_std_m > 0:
        points, boxes = translate_frame(points, boxes, offset)
        shift = np.eye(4)
        shift[:3, 3] = offset
        matrix = shift @ matrix
    boxes[:, 6] = np.arctan2(np.sin(boxes[:, 6]), np.cos(boxes[:, 6]))
    return points, boxes, matrix
