"""ORACLE detector: ground-truth boxes projected into the image, with controlled errors.

For ablations and the synthetic demo only; it reads the labels it is meant to produce, so its
results are never a detector's results (its rows carry source "oracle" and prompts
"oracle:<track id>"). Per GT box: the 2D box is the bounding rectangle of the visible pixels of
its instance when the log has instance images (synthetic logs: occlusion handled exactly),
else of its 8 projected corners clipped to the image (boxes with a corner behind the camera
are skipped). Then: each box is missed with probability `miss_rate`, its centre and size are
perturbed by Gaussian noise of `noise` times its size, and Poisson(`false_positives_per_image`)
random boxes with random classes are added. Randomness is seeded per (seed, scene, frame,
camera), so a run is reproducible and independent of batch order.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.boxes import box_corners
from cm3d_pipeline.classes import CLASS_INDEX, CLASSES
from cm3d_pipeline.labeling.detectors.base import CameraView, Detections, DetectorBackend
from cm3d_pipeline.labeling.detectors.errors import BackendConfigError
from cm3d_pipeline.projection import points_to_pixels

_MIN_DEPTH_M = 0.1


def _instance_of_track(track_id: str) -> int | None:
    """Instance-image value of a synthetic track id "<scene>:<k>" (synth/world.py rule), else None."""
    head, sep, tail = str(track_id).rpartition(":")
    return int(tail) if sep and tail.isdigit() else None


def projected_gt_boxes(view: CameraView, *, min_side_px: float = 4.0, min_pixels: int = 20,
                       min_lidar_points: int = 0) -> tuple[NDArray, list[str], list[str]]:
    """Ground-truth boxes of a view as 2D pixel boxes.

    Args:
        view: a camera view with annotations (None or empty gives no boxes).
        min_side_px: drop boxes whose clipped width or height is smaller.
        min_pixels: with an instance image, drop objects with fewer visible pixels.
        min_lidar_points: drop boxes with fewer LiDAR points (num_points < 0, unknown, is kept).

    Returns:
        boxes (N, 4) float64 stored pixels, their classes, their track ids.
    """
    if view.annotations is None or view.annotations.num_rows == 0:
        return np.zeros((0, 4)), [], []
    a = view.annotations.to_pydict()
    w, h = view.size
    visible = instance_boxes(view.instance_ids) if view.instance_ids is not None else None
    boxes, classes, tracks = [], [], []
    for i in range(len(a["x"])):
        if a["class"][i] not in CLASS_INDEX or 0 <= a["num_points"][i] < min_lidar_points:
            continue
        box = _box_from_instance(visible, a["track_id"][i], min_pixels) if visible is not None else \
            _box_from_corners(view, [a[k][i] for k in ("x", "y", "z", "length", "width", "height", "yaw")])
        if box is None or box[2] - box[0] < min_side_px or box[3] - box[1] < min_side_px:
            continue
        boxes.append(np.clip(box, 0.0, [w, h, w, h])); classes.append(a["class"][i]); tracks.append(str(a["track_id"][i]))
    return np.asarray(boxes, dtype=np.float64).reshape(-1, 4), classes, tracks


def _box_from_corners(view: CameraView, box7: list[float]) -> NDArray | None:
    corners = box_corners(np.array(box7[:3]), np.array(box7[3:6]), np.array([box7[6]]))[0]
    uv, depth, _ = points_to_pixels(corners, view.info, view.T_global_from_ego)
    if (depth <= _MIN_DEPTH_M).any():
        return None
    w, h = view.size
    x1, y1 = uv.min(axis=0)
    x2, y2 = uv.max(axis=0)
    if x2 <= 0 or y2 <= 0 or x1 >= w or y1 >= h:
        return None
    return np.clip(np.array([x1, y1, x2, y2]), 0.0, [w, h, w, h])


def instance_boxes(instance_ids: NDArray) -> dict[int, tuple[NDArray, int]]:
    """Every instance of an instance image (value > 0): its pixel box [x1, y1, x2 + 1, y2 + 1] and
    its pixel count, in one pass over the image (not one pass per instance)."""
    flat = np.flatnonzero(instance_ids)  # one index array: half the cost of 2D nonzero
    if not len(flat):
        return {}
    values = instance_ids.reshape(-1)[flat]
    ys, xs = np.divmod(flat, instance_ids.shape[1])
    order = np.argsort(values, kind="stable")
    values, xs, ys = values[order], xs[order], ys[order]
    starts = np.flatnonzero(np.r_[True, values[1:] != values[:-1]])
    counts = np.diff(np.r_[starts, len(values)])
    lo_x, hi_x = np.minimum.reduceat(xs, starts), np.maximum.reduceat(xs, starts)
    lo_y, hi_y = np.minimum.reduceat(ys, starts), np.maximum.reduceat(ys, starts)
    return {int(values[s]): (np.array([lo_x[j], lo_y[j], hi_x[j] + 1, hi_y[j] + 1], dtype=np.float64), int(counts[j]))
            for j, s in enumerate(starts)}


def _box_from_instance(visible: dict[int, tuple[NDArray, int]], track_id: str, min_pixels: int) -> NDArray | None:
    k = _instance_of_track(track_id)
    if k is None or k not in visible or visible[k][1] < max(1, min_pixels):
        return None
    return visible[k][0].copy()


class OracleDetector(DetectorBackend):
    """ORACLE: projected ground truth with noise, misses and false positives (see module doc).

    Args:
        noise: std of centre and size perturbation as a fraction of the box size (0 = exact).
        miss_rate: probability of dropping each GT box, in [0, 1].
        false_positives_per_image: mean of the Poisson number of random boxes added per image.
        seed: base seed of the per-image generators.
        min_side_px, min_pixels, min_lidar_points: visibility filters (projected_gt_boxes).
    """

    name = "oracle"
    is_oracle = True
    needs_pixels = False  # boxes come from the annotations and instance images

    def __init__(self, *, noise: float = 0.0, miss_rate: float = 0.0, false_positives_per_image: float = 0.0,
                 seed: int = 0, min_side_px: float = 4.0, min_pixels: int = 20, min_lidar_points: int = 1) -> None:
        if noise < 0 or not 0 <= miss_rate <= 1 or false_positives_per_image < 0:
            raise BackendConfigError(self.name, "noise/miss_rate/false_positives_per_image",
                                     (noise, miss_rate, false_positives_per_image), "noise >= 0, miss_rate in [0, 1], rate >= 0")
        self.noise, self.miss_rate, self.fp_rate = float(noise), float(miss_rate), float(false_positives_per_image)
        self.seed = int(seed)
        self.filters = {"min_side_px": min_side_px, "min_pixels": min_pixels, "min_lidar_points": min_lidar_points}

    def _rng(self, view: CameraView) -> np.random.Generator:
        return np.random.default_rng([self.seed, view.frame, zlib.crc32(f"{view.scene}/{view.camera}".encode())])

    def _one(self, view: CameraView) -> Detections:
        rng = self._rng(view)
        w, h = view.size
        boxes, classes, tracks = projected_gt_boxes(view, **self.filters)
        keep = rng.random(len(boxes)) >= self.miss_rate
        boxes, classes = boxes[keep], [c for c, k in zip(classes, keep) if k]
        prompts = [f"oracle:{t}" for t, k in zip(tracks, keep) if k]
        if self.noise > 0 and len(boxes):
            size = boxes[:, 2:] - boxes[:, :2]
            centre = (boxes[:, 2:] + boxes[:, :2]) / 2 + rng.normal(0, self.noise, size.shape) * size
            size = size * np.exp(rng.normal(0, self.noise, size.shape))
            boxes = np.clip(np.hstack([centre - size / 2, centre + size / 2]), 0.0, [w, h, w, h])
        scores = np.ones(len(boxes))
        n_fp = int(rng.poisson(self.fp_rate)) if self.fp_rate > 0 else 0
        if n_fp:
            size = rng.uniform(0.03, 0.25, (n_fp, 2)) * [w, h]
            corner = rng.uniform(0, 1, (n_fp, 2)) * ([w, h] - size)
            boxes = np.vstack([boxes, np.hstack([corner, corner + size])])
            classes += [CLASSES[i] for i in rng.integers(0, len(CLASSES), n_fp)]
            prompts += ["oracle:false_positive"] * n_fp
            scores = np.concatenate([scores, rng.uniform(0.1, 0.5, n_fp)])
        return Detections(boxes.reshape(-1, 4), tuple(classes), scores, tuple(prompts))

    def detect(self, views: Sequence[CameraView]) -> list[Detections]:
        return [self._one(v) for v in views]
