"""Shared pieces of the dataset importers: a scene plan, writing it as one log, frame helpers.

Every importer first builds a `ScenePlan` (calibration, the file and pose of every sweep and
image, keyframes with their ground-truth boxes, lanes) while checking that every file it lists
exists, and only then streams the plan into a `SceneLogWriter`. A missing or malformed input
therefore fails before any output is opened, and a failure while writing leaves no partial log
(the writer writes to a hidden temporary file and renames it only on success).
"""

from __future__ import annotations

import json
import logging
import re
from collections import Counter
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from cm3d_pipeline.errors import Cm3dError, DatasetError
from cm3d_pipeline.geometry import make_transform, matrix_to_quat
from cm3d_pipeline.paths import MAX_NAME, SCENE_NAME_RULE, valid_scene_name
from cm3d_pipeline.sensors.image_header import has_end_marker
from cm3d_pipeline.sensors.records import CameraInfo, Lane

logger = logging.getLogger(__name__)

PointReader = Callable[[Path], tuple[NDArray, NDArray | None]]
"""Reads one sweep file: (N, 4) float32 x, y, z, intensity in the LiDAR frame, and (N,) ring or None."""


MAX_POINT_RANGE_M = 1000.0  # no automotive LiDAR returns beyond this: larger values mean a mis-read layout


def check_plausible_points(points: NDArray, path: Path, hint: str) -> None:
    """Refuse points (N, 4: x, y, z, intensity) that no LiDAR gives: non-finite, beyond
    MAX_POINT_RANGE_M, or negative intensity, which is what reading another layout gives.

    Raises:
        DatasetError: naming the file, the first bad point, and `hint` (what to check).
    """
    bad = ~np.isfinite(points).all(axis=1)
    bad |= np.linalg.norm(np.nan_to_num(points[:, :3]), axis=1) > MAX_POINT_RANGE_M
    bad |= np.nan_to_num(points[:, 3]) < 0
    if bad.any():
        i = int(np.argmax(bad))
        raise DatasetError(path, f"{int(bad.sum())} of {len(points)} points are implausible (first: point {i} = "
                                 f"{np.round(points[i], 2).tolist()}: non-finite, beyond {MAX_POINT_RANGE_M:g} m or negative "
                                 f"intensity); {hint}")


@dataclass(frozen=True)
class SweepSource:
    """One LiDAR sweep to import: its file and the ego pose (4, 4) at its own timestamp."""

    timestamp_ns: int
    path: Path
    T_global_from_ego: NDArray
    num_features: int = 5  # float32 values per point in the file, as the source declares them


@dataclass(frozen=True)
class ImageSource:
    """One camera image to import: its file and the ego pose (4, 4) at the image timestamp."""

    camera: str
    timestamp_ns: int
    path: Path
    T_global_from_ego: NDArray


@dataclass(frozen=True)
class KeyframeSource:
    """A keyframe: its LiDAR time, each camera's image time (None: no image) and its boxes.

    `boxes` is a BOX_SCHEMA table in the global frame, or None when the dataset has no ground
    truth for this keyframe (then no /annotations message is written for it).
    """

    token: str
    lidar_timestamp_ns: int
    camera_timestamps_ns: dict[str, int | None]
    boxes: pa.Table | None


@dataclass
class ScenePlan:
    """Everything one log will hold, with files not yet read (see module docstring)."""

    name: str
    dataset: str
    cameras: list[CameraInfo]
    T_ego_from_lidar: NDArray
    sweeps: list[SweepSource]
    images: list[ImageSource]
    keyframes: list[KeyframeSource]
    lanes: list[Lane] = field(default_factory=list)
    description: str = ""
    dropped: Counter = field(default_factory=Counter)


@dataclass(frozen=True)
class ImportResult:
    """What one imported log holds (printed by `cm3d import`).

    Attributes:
        dropped: per source category, the boxes that map to no detection class and were left out.
    """

    path: Path
    scene: str
    keyframes: int
    sweeps: int
    images: int
    boxes: int
    lanes: int
    dropped: dict[str, int]

    def summary(self) -> str:
        """One line for the console."""
        text = (f"{self.path}: scene {self.scene}, {self.keyframes} keyframes, {self.sweeps} sweeps, "
                f"{self.images} images, {self.boxes} boxes, {self.lanes} lanes")
        if self.dropped:
            text += f" ({sum(self.dropped.values())} boxes of unmapped categories dropped)"
        return text


# -- inputs and outputs ---------------------------------------------------------------------------
def require_file(path: Path, listed_in: str | Path) -> Path:
    """Return `path` if it is a file, else raise a DatasetError naming it and what listed it."""
    if not path.is_file():
        raise DatasetError(path, f"file listed in {listed_in} is missing")
    return path


def check_outputs(out_dir: Path, scene_names: Iterable[str], overwrite: bool) -> None:
    """Fail before any work when a target log exists and overwrite is off."""
    for name in scene_names:
        path = log_path(out_dir, name)
        if path.exists() and not overwrite:
            raise Cm3dError(f"{path}: a sensor log already exists (pass --overwrite to replace it)")


def log_path(out_dir: Path, scene_name: str) -> Path:
    """Where the log of a scene goes: OUT/<scene_name>.mcap.

    Raises:
        Cm3dError: the name is not a valid scene name (`paths.SCENE_NAME_RULE`), which the
            discovery sensor would skip.
    """
    if not valid_scene_name(scene_name):
        raise Cm3dError(f"scene name {scene_name[:MAX_NAME + 8]!r}{'...' if len(scene_name) > MAX_NAME + 8 else ''} "
                        f"is not valid: {SCENE_NAME_RULE}")
    return Path(out_dir) / f"{scene_name}.mcap"


def safe_scene_name(text: str) -> str:
    """A scene name derived from a file or token, with characters a partition key cannot hold
    replaced by '_' (e.g. the '+' of nuScenes log names), cut to `paths.MAX_NAME`."""
    name = re.sub(r"[^A-Za-z0-9_.-]", "_", text).lstrip("._-")[:MAX_NAME]
    return name or "scene"


def load_data_json(name: str) -> dict:
    """A JSON table shipped in cm3d_pipeline/data/."""
    text = resources.files("cm3d_pipeline").joinpath("data", name).read_text(encoding="utf-8")
    return json.loads(text)


def image_format(path: Path) -> str:
    """'jpeg' or 'png' from the file suffix."""
    suffix = path.suffix.lower()
    if suffix in (".jpg", ".jpeg"):
        return "jpeg"
    if suffix == ".png":
        return "png"
    raise DatasetError(path, f"unsupported image type {suffix!r} (expected .jpg or .png)")


def seconds_to_ns(t_s: float) -> int:
    """A timestamp in float seconds (microsecond resolution, as nuScenes/mmdet3d) to integer ns."""
    return int(round(float(t_s) * 1e6)) * 1000


# -- frames ---------------------------------------------------------------------------------------
def as_rigid(T: NDArray) -> NDArray:
    """The (4, 4) rigid transform exactly as a log stores it (rotation re-orthonormalised
    through its quaternion), so that derived poses compose with the stored ones without drift."""
    T = np.asarray(T, dtype=np.float64)
    return make_transform(matrix_to_quat(T[:3, :3]), T[:3, 3])


def quats_to_matrices(q_wxyz: NDArray) -> NDArray:
    """Rotation matrices (N, 3, 3) of scalar-first quaternions (N, 4), normalised first."""
    q = np.asarray(q_wxyz, dtype=np.float64).reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], axis=1)


def heading_in_parent(R_parent_from_child: NDArray, yaw_child: NDArray) -> NDArray:
    """Yaw (rad) in the parent frame of the x axis of boxes upright in the child frame.

    Args:
        R_parent_from_child: (3, 3) or (N, 3, 3) rotation(s).
        yaw_child: (N,) headings about the child +z axis.
    """
    yaw = np.asarray(yaw_child, dtype=np.float64).reshape(-1)
    d = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], -1)
    d_parent = np.einsum("...ij,...j->...i", np.asarray(R_parent_from_child), d)
    return np.arctan2(d_parent[..., 1], d_parent[..., 0])


def lift_horizontal(R_parent_from_child: NDArray, xy_child: NDArray) -> NDArray:
    """Parent-frame xy of vectors that are horizontal in the parent frame, given their child xy.

    Inverts "rotate a parent-horizontal vector into the child frame and drop its z": the child
    z component is recovered from the constraint that the parent z component is 0. Used for
    headings and velocities that mmdet3d moved from the global into the LiDAR frame.

    Args:
        R_parent_from_child: (3, 3) rotation, not close to 90 degrees of tilt.
        xy_child: (N, 2) child-frame x, y components.

    Returns:
        (N, 2) parent-frame x, y components.
    """
    R = np.asarray(R_parent_from_child, dtype=np.float64)
    xy = np.asarray(xy_child, dtype=np.float64).reshape(-1, 2)
    z = -(R[2, 0] * xy[:, 0] + R[2, 1] * xy[:, 1]) / R[2, 2]
    v = np.concatenate([xy, z[:, None]], axis=1) @ R.T
    return v[:, :2]


# -- attributes -----------------------------------------------------------------------------------
def attributes_from_motion(classes: Sequence[str], speed_mps: NDArray) -> list[str]:
    """nuScenes attribute per box from its class and ground speed (data/importer_attributes.json).

    Moving boxes (speed above the table's threshold) get the class's moving attribute, others
    (and NaN speeds) the stationary one; cones and barriers get "".
    """
    table = load_data_json("importer_attributes.json")
    threshold = float(table["moving_speed_mps"])
    out = []
    for cls, speed in zip(classes, np.asarray(speed_mps, dtype=np.float64)):
        key = "moving" if np.isfinite(speed) and speed > threshold else "stationary"
        out.append(table[key].get(cls, ""))
    return out


# -- writing --------------------------------------------------------------------------------------
def write_scene(plan: ScenePlan, out_dir: Path, read_points: PointReader, *, overwrite: bool) -> ImportResult:
    """Stream a plan into OUT/<scene>.mcap in time order; atomic (see module docstring).

    Raises:
        DatasetError: a sweep or image file cannot be read.
        Cm3dError: the log exists and overwrite is off, or the plan is inconsistent.
    """
    from cm3d_pipeline.sensors.writer import SceneLogWriter

    path = log_path(out_dir, plan.name)
    events: list[tuple[int, int, object]] = [(s.timestamp_ns, 0, s) for s in plan.sweeps]
    events += [(im.timestamp_ns, 1, im) for im in plan.images]
    events += [(kf.lidar_timestamp_ns, 2, kf) for kf in plan.keyframes if kf.boxes is not None]
    events.sort(key=lambda e: (e[0], e[1]))
    if not events:
        raise Cm3dError(f"scene {plan.name}: nothing to write")
    n_boxes, cut_off = 0, []
    with SceneLogWriter(path, scene_name=plan.name, dataset=plan.dataset, cameras=plan.cameras,
                        T_ego_from_lidar=plan.T_ego_from_lidar, description=plan.description,
                        overwrite=overwrite) as writer:
        if plan.lanes:
            writer.write_map(plan.lanes, events[0][0])
        done = 0
        for _t, _order, item in events:
            if isinstance(item, SweepSource):
                points, ring = read_points(item.path)
                writer.write_sweep(item.timestamp_ns, points, item.T_global_from_ego, ring=ring)
                done += 1
                if done % 50 == 0:
                    logger.info("%s: %d/%d sweeps written", plan.name, done, len(plan.sweeps))
            elif isinstance(item, ImageSource):
                data = _read_bytes(item.path)
                if not has_end_marker(data):
                    cut_off.append(item.path)
                writer.write_camera(item.camera, item.timestamp_ns, item.T_global_from_ego,
                                    image=data, image_format=image_format(item.path))
            else:
                writer.write_annotations(item.lidar_timestamp_ns, item.boxes)
                n_boxes += item.boxes.num_rows
        for kf in plan.keyframes:
            writer.add_keyframe(kf.token, kf.lidar_timestamp_ns, kf.camera_timestamps_ns)
    if cut_off:  # written as they are: the reader refuses to decode them, which fails only their own keyframes
        logger.warning("scene %s: %d image file(s) end without an end-of-image marker (cut off?), e.g. %s: a detector "
                       "or segmenter that decodes images fails their keyframes, the others are labelled",
                       plan.name, len(cut_off), cut_off[0])
    result = ImportResult(path=path, scene=plan.name, keyframes=len(plan.keyframes), sweeps=len(plan.sweeps),
                          images=len(plan.images), boxes=n_boxes, lanes=len(plan.lanes), dropped=dict(plan.dropped))
    logger.debug("%s", result.summary())  # `cm3d import` prints it; once is enough
    if plan.dropped:
        logger.info("%s: dropped boxes per category: %s", plan.name, dict(sorted(plan.dropped.items())))
    return result


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise DatasetError(path, f"cannot read ({exc.strerror})") from exc
