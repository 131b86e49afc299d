"""Rigid transforms and quaternions, vectorised. Quaternions here are scalar-first [w, x, y, z]."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def quat_to_matrix(q_wxyz: NDArray) -> Array:
    """Rotation matrix (3x3) of a unit quaternion given scalar-first [w, x, y, z]."""
    w, x, y, z = (float(v) for v in np.asarray(q_wxyz, dtype=np.float64) / np.linalg.norm(q_wxyz))
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(R: NDArray) -> Array:
    """Scalar-first unit quaternion [w, x, y, z] of a 3x3 rotation matrix (w >= 0)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.trace(R)
    if t > 0:
        s = np.sqrt(t + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def yaw_to_quat(yaw_rad: float) -> Array:
    """Scalar-first quaternion of a rotation by yaw about +z."""
    return np.array([np.cos(yaw_rad / 2), 0.0, 0.0, np.sin(yaw_rad / 2)])


def quat_to_yaw(q_wxyz: NDArray) -> float:
    """Yaw about +z of a scalar-first quaternion; correct with pitch and roll (METHOD.md 4)."""
    w, x, y, z = (float(v) for v in q_wxyz)
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def make_transform(rotation: NDArray, translation: NDArray) -> Array:
    """4x4 homogeneous transform from a 3x3 rotation (or [w,x,y,z] quaternion) and a translation."""
    rotation = np.asarray(rotation, dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(rotation) if rotation.shape == (4,) else rotation
    T[:3, 3] = np.asarray(translation, dtype=np.float64)
    return T


def invert_transform(T: NDArray) -> Array:
    """Inverse of a 4x4 rigid transform."""
    T = np.asarray(T, dtype=np.float64)
    inv = np.eye(4)
    inv[:3, :3] = T[:3, :3].T
    inv[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return inv


def transform_points(T: NDArray, points: NDArray) -> NDArray:
    """Apply a 4x4 transform to an (N, 3+) array; extra columns pass through unchanged."""
    points = np.asarray(points)
    out = points.copy()
    xyz = points[:, :3].astype(np.float64) @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3]
    out[:, :3] = xyz.astype(points.dtype, copy=False)
    return out


def yaw_of_transform(T: NDArray) -> float:
    """Heading (yaw about +z) of the x axis of a 4x4 transform's rotation."""
    return float(np.arctan2(T[1, 0], T[0, 0]))


def wrap_angle(angle_rad: NDArray | float) -> NDArray | float:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(angle_rad) + np.pi) % (2 * np.pi) - np.pi
