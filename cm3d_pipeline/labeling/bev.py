"""SAM3D-style class-agnostic LiDAR-only boxes from a bird's-eye-view rendering (METHOD.md section 2).

Frames: the BEV image is in the keyframe's LiDAR frame: column = floor((x + range) / cell),
row = floor((y + range) / cell), so pixel angles equal metric angles. Returned boxes are in
the global frame (BOX_SCHEMA, class "object", source "sam3d" or "bev_components").

Backends: "sam" prompts a point-prompt segmenter (passed in, see `PointPromptSegmenter`; the
pipeline's is `segmenters.sam.SamSegmenter`) with a grid of points on non-black pixels of the RGB
rendering and keeps masks by predicted IoU, stability and mask NMS;
"components" (offline, no SAM weights) takes the 8-connected components of the non-ground
occupancy image as the masks, score = the fill ratio of the component in its rectangle.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from cm3d_pipeline.boxes import boxes_table, empty_boxes
from cm3d_pipeline.classes import AGNOSTIC_CLASS
from cm3d_pipeline.geometry import wrap_angle, yaw_of_transform
from cm3d_pipeline.labeling.config import BevConfig


class PointPromptSegmenter(Protocol):
    """A promptable segmenter (SAM) driven by single foreground points."""

    name: str

    def segment_points(self, image_rgb: NDArray, points_px: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        """Masks for point prompts.

        Args:
            image_rgb: (H, W, 3) uint8.
            points_px: (P, 2) float pixel coordinates (column, row), one prompt each.

        Returns:
            masks (P, H, W) bool, predicted IoU (P,), stability score (P,).
        """
        ...


@dataclass(frozen=True)
class BevImage:
    """The rendered BEV image and the per-point bookkeeping the boxes need.

    Attributes:
        rgb: (S, S, 3) uint8 rainbow-coloured log1p(intensity), ground and empty cells black,
            dilated once (S = config.image_size_px); None when rendered without colour (the
            "components" backend reads only `occupied`).
        occupied: (S, S) bool non-black pixels (after dilation).
        ground_z_m: the ground height (modal 1 cm bin), LiDAR frame.
    """

    rgb: NDArray | None
    occupied: NDArray
    ground_z_m: float


@dataclass
class BevResult:
    """LiDAR-only boxes of a frame and how they were made."""

    boxes: pa.Table
    backend: str
    num_masks: int
    reason: str = ""


def render_bev(points_lidar: NDArray, config: BevConfig, *, colour: bool = True) -> BevImage:
    """Render (N, >=4) LiDAR-frame points (x, y, z, intensity) into the BEV image (colour=False: no `rgb`)."""
    s = config.image_size_px
    if len(points_lidar) == 0:
        return BevImage(np.zeros((s, s, 3), np.uint8) if colour else None, np.zeros((s, s), bool), 0.0)
    x, y, z, intensity = (np.asarray(points_lidar[:, i], dtype=np.float64) for i in range(4))  # the columns used, not all
    ground = _ground_height(z, config.ground_bin_m)
    col = np.floor((x + config.range_m) / config.cell_m).astype(np.int64)
    row = np.floor((y + config.range_m) / config.cell_m).astype(np.int64)
    inside = (col >= 0) & (col < s) & (row >= 0) & (row < s) & (z >= ground + config.ground_margin_m)
    value = np.log1p(np.maximum(intensity[inside], 0.0))
    span = value.max() - value.min() if len(value) else 0.0
    level = np.zeros(len(value)) if span <= 0 else (value - value.min()) / span
    grey = np.zeros((s, s), np.uint8)
    # Several points per cell: keep the brightest (a max-pool over the points in the cell).
    np.maximum.at(grey, (row[inside], col[inside]), (1 + level * 254).astype(np.uint8))
    kernel = np.ones((config.dilation_px, config.dilation_px), np.uint8)
    grey = cv2.dilate(grey, kernel, iterations=1)
    occupied = grey > 0
    if not colour:
        return BevImage(None, occupied, ground)
    rgb = cv2.applyColorMap(grey, cv2.COLORMAP_RAINBOW)[:, :, ::-1].copy()
    rgb[~occupied] = 0
    return BevImage(rgb, occupied, ground)


_MAX_HISTOGRAM_BINS = 1 << 22  # a wider height span (outliers km away) counts its bins with np.unique


def _ground_height(z: NDArray, bin_m: float) -> float:
    """The modal height of the points in bins of bin_m (the ground, for a driving scene); ties: the lowest bin.

    One bincount over the span of bins instead of np.unique's sort; the same bin wins.
    """
    bins = np.floor(z / bin_m).astype(np.int64)
    lo = int(bins.min())
    if int(bins.max()) - lo >= _MAX_HISTOGRAM_BINS:
        return _ground_height_reference(z, bin_m)
    return float((lo + int(np.argmax(np.bincount(bins - lo)))) * bin_m)


def _ground_height_reference(z: NDArray, bin_m: float) -> float:
    """_ground_height through np.unique's sort (its test oracle and the benchmark's reference)."""
    values, counts = np.unique(np.floor(z / bin_m).astype(np.int64), return_counts=True)
    return float(values[np.argmax(counts)] * bin_m)


def component_masks(bev: BevImage) -> tuple[list[NDArray], NDArray]:
    """Offline backend: 8-connected components of the occupancy image as pixel lists.

    Returns:
        per component an (K, 2) float32 array of (column, row) pixel centres, and scores (filled
        later from the rectangles: returned as NaN here).
    """
    n, labels = cv2.connectedComponents(bev.occupied.astype(np.uint8), connectivity=8)
    if n <= 1:
        return [], np.zeros(0)
    rows, cols = np.nonzero(labels)
    lab = labels[rows, cols]
    order = np.argsort(lab, kind="stable")
    splits = np.searchsorted(lab[order], np.arange(1, n + 1))
    pix = np.stack([cols[order], rows[order]], 1).astype(np.float32) + 0.5
    groups = [pix[splits[i]:splits[i + 1]] for i in range(n - 1)]
    return groups, np.full(len(groups), np.nan)


def sam_masks(bev: BevImage, segmenter: PointPromptSegmenter, config: BevConfig) -> tuple[list[NDArray], NDArray]:
    """SAM backend: grid prompts on non-black pixels, IoU/stability filters, greedy mask NMS."""
    s = config.image_size_px
    centres = (np.arange(config.grid_size) + 0.5) * s / config.grid_size
    gx, gy = np.meshgrid(centres, centres)
    grid = np.stack([gx.ravel(), gy.ravel()], 1)
    on = bev.occupied[grid[:, 1].astype(int), grid[:, 0].astype(int)]
    if not on.any():
        return [], np.zeros(0)
    masks, iou, stability = segmenter.segment_points(bev.rgb, grid[on])
    keep = (np.asarray(iou) >= config.min_predicted_iou) & (np.asarray(stability) >= config.min_stability)
    masks, iou = np.asarray(masks, bool)[keep], np.asarray(iou, float)[keep]
    chosen = _mask_nms(masks, iou, config.mask_nms_iou)
    groups = []
    for i in chosen:
        rows, cols = np.nonzero(masks[i])
        groups.append(np.stack([cols, rows], 1).astype(np.float32) + 0.5)
    return groups, iou[chosen]


def _mask_nms(masks: NDArray, scores: NDArray, iou_threshold: float, chunk_px: int = 1 << 24) -> list[int]:
    """Greedy mask NMS: highest score first, drop masks overlapping a kept one by IoU > threshold.

    Memory stays bounded for the full SAM3D setting (up to 32 x 32 prompts on 600 x 600 masks,
    where an (M, H*W) float copy and its product would take gigabytes): only pairs whose IoU upper
    bound min(area_i, area_j, box overlap) / (area_i + area_j - that) exceeds the threshold (box
    overlap of the masks' bounding boxes) are compared pixel by pixel, inside the kept mask's
    bounding box, at most `chunk_px` pixels at a time. Same result as the full (M, M) IoU matrix.

    Args:
        masks: (M, H, W) bool.
        scores: (M,) the ranking (predicted IoU).

    Returns:
        indices of the kept masks, best first.
    """
    m = len(masks)
    if m == 0:
        return []
    h, w = masks.shape[1:]
    area = masks.sum((1, 2), dtype=np.int64)
    rows, cols = masks.any(2), masks.any(1)
    # Bounding boxes [r0, r1) x [c0, c1); an empty mask gets an empty box at the origin.
    r0, c0 = rows.argmax(1), cols.argmax(1)
    r1 = np.where(area > 0, h - rows[:, ::-1].argmax(1), 0)
    c1 = np.where(area > 0, w - cols[:, ::-1].argmax(1), 0)
    order = np.argsort(-np.asarray(scores), kind="stable")
    done = np.zeros(m, bool)  # kept, or suppressed by a kept mask
    keep: list[int] = []
    for i in order:  # one step per mask; pixel work only for the kept ones
        if done[i]:
            continue
        keep.append(int(i))
        done[i] = True
        overlap = (np.clip(np.minimum(r1, r1[i]) - np.maximum(r0, r0[i]), 0, None)
                   * np.clip(np.minimum(c1, c1[i]) - np.maximum(c0, c0[i]), 0, None))
        bound = np.minimum(np.minimum(area, area[i]), overlap)
        upper = bound / np.maximum(area + area[i] - bound, 1.0)
        candidates = np.flatnonzero(~done & (upper > iou_threshold))
        if not len(candidates):
            continue
        rs, cs = slice(r0[i], r1[i]), slice(c0[i], c1[i])
        own = masks[i, rs, cs]
        step = max(1, chunk_px // max(own.size, 1))
        for start in range(0, len(candidates), step):  # chunks of candidates, not single masks
            idx = candidates[start:start + step]
            inter = (masks[idx, rs, cs] & own).sum((1, 2), dtype=np.int64)  # only the window is copied
            iou = inter / np.maximum(area[idx] + area[i] - inter, 1.0)
            done[idx[iou > iou_threshold]] = True
    return keep


def rectangles(groups: list[NDArray], config: BevConfig) -> NDArray:
    """(M, 6) cx, cy (m, LiDAR frame), length >= width (m), yaw (rad, [-pi/2, pi/2)), fill ratio."""
    out = np.zeros((len(groups), 6))
    for i, pix in enumerate(groups):
        (cx, cy), (a, b), _ = cv2.minAreaRect(pix)
        # +1 px: pixel centres to pixel extents; minus the growth of the one dilation.
        grow = 1.0 - (config.dilation_px - 1)
        corners = cv2.boxPoints(((cx, cy), (max(a + grow, 1.0), max(b + grow, 1.0)), _))
        e1, e2 = corners[1] - corners[0], corners[2] - corners[1]
        long_edge = e1 if np.hypot(*e1) >= np.hypot(*e2) else e2
        length, width = max(np.hypot(*e1), np.hypot(*e2)), min(np.hypot(*e1), np.hypot(*e2))
        yaw = float(wrap_angle(np.arctan2(long_edge[1], long_edge[0]) * 2) / 2)
        fill = len(pix) / max(length * width, 1.0)
        out[i] = (cx * config.cell_m - config.range_m, cy * config.cell_m - config.range_m,
                  length * config.cell_m, width * config.cell_m, yaw, min(fill, 1.0))
    return out


def bev_boxes(points_lidar: NDArray, T_global_from_lidar: NDArray, config: BevConfig, *,
              segmenter: PointPromptSegmenter | None = None, scene: str = "", frame: int = -1, timestamp_ns: int = 0) -> BevResult:
    """Class-agnostic LiDAR-only boxes of one frame (global frame, BOX_SCHEMA).

    Args:
        points_lidar: (N, >=4) accumulated points in the keyframe's LiDAR frame.
        T_global_from_lidar: (4, 4) keyframe LiDAR pose.
        config: BEV parameters; config.backend "sam" needs `segmenter`.
        segmenter: the point-prompt segmenter of the "sam" backend.

    Raises:
        LabelingConfigError: backend "sam" without a segmenter.
    """
    from cm3d_pipeline.labeling.config import LabelingConfigError

    if config.backend == "sam" and segmenter is None:
        raise LabelingConfigError("bev.backend", "sam", "needs a point-prompt segmenter; use 'components' offline")
    backend = "sam3d" if config.backend == "sam" else "bev_components"
    if len(points_lidar) == 0:
        return BevResult(empty_boxes(), backend, 0, "no_lidar_points")
    bev = render_bev(points_lidar, config, colour=segmenter is not None and config.backend == "sam")
    groups, scores = sam_masks(bev, segmenter, config) if segmenter is not None and config.backend == "sam" else component_masks(bev)
    rect = rectangles(groups, config)
    area, aspect = rect[:, 2] * rect[:, 3], rect[:, 2] / np.maximum(rect[:, 3], 1e-9)
    ok = (area >= config.min_area_m2) & (area <= config.max_area_m2) & (aspect >= config.min_aspect) & (aspect <= config.max_aspect)
    rect, scores = rect[ok], np.where(np.isnan(scores), rect[:, 5], scores)[ok] if len(rect) else scores
    bottom, height = _heights(np.asarray(points_lidar[:, :3], np.float64), rect)
    tall = height > config.min_height_m
    rect, scores, bottom, height = rect[tall], scores[tall], bottom[tall], height[tall]
    if len(rect) == 0:
        return BevResult(empty_boxes(), backend, len(groups), "no_rectangle_passed_the_filters" if groups else "no_masks")
    T = np.asarray(T_global_from_lidar, dtype=np.float64)
    centre = np.stack([rect[:, 0], rect[:, 1], bottom + height / 2], 1) @ T[:3, :3].T + T[:3, 3]
    yaw = np.asarray(wrap_angle(rect[:, 4] + yaw_of_transform(T)))
    boxes = boxes_table({"scene": scene, "frame": frame, "timestamp": timestamp_ns, "class": AGNOSTIC_CLASS, "score": scores,
                         "x": centre[:, 0], "y": centre[:, 1], "z": centre[:, 2], "length": rect[:, 2], "width": rect[:, 3],
                         "height": height, "yaw": yaw, "source": backend, "heading_source": "bev_rectangle"})
    return BevResult(boxes, backend, len(groups))


def _heights(points: NDArray, rect: NDArray) -> tuple[NDArray, NDArray]:
    """Bottom (min z) and height (max z - min z) of the (N, >=3) points inside each rotated rectangle.

    The points are sorted by x once (any order among equal x: min and max do not depend on it).
    """
    bottom, height = np.zeros(len(rect)), np.zeros(len(rect))
    if len(rect) == 0:
        return bottom, height
    points = points[np.argsort(points[:, 0])]
    xs = points[:, 0]
    for i, (cx, cy, length, width, yaw, _) in enumerate(rect):  # one step per rectangle
        r = np.hypot(length, width) / 2
        lo, hi = np.searchsorted(xs, [cx - r, cx + r])
        p = points[lo:hi]
        dx, dy = p[:, 0] - cx, p[:, 1] - cy
        c, s = np.cos(yaw), np.sin(yaw)
        inside = (np.abs(c * dx + s * dy) <= length / 2) & (np.abs(-s * dx + c * dy) <= width / 2)
        if inside.any():
            z = p[inside, 2]
            bottom[i], height[i] = z.min(), z.max() - z.min()
    return bottom, height


def _heights_reference(points: NDArray, rect: NDArray) -> tuple[NDArray, NDArray]:
    """_heights with a stable sort and one gather per rectangle (its test oracle and the benchmark's reference)."""
    bottom, height = np.zeros(len(rect)), np.zeros(len(rect))
    order = np.argsort(points[:, 0], kind="stable")
    xs = points[order, 0]
    for i, (cx, cy, length, width, yaw, _) in enumerate(rect):
        r = np.hypot(length, width) / 2
        lo, hi = np.searchsorted(xs, [cx - r, cx + r])
        p = points[order[lo:hi]]
        dx, dy = p[:, 0] - cx, p[:, 1] - cy
        c, s = np.cos(yaw), np.sin(yaw)
        inside = (np.abs(c * dx + s * dy) <= length / 2) & (np.abs(-s * dx + c * dy) <= width / 2)
        if inside.any():
            bottom[i], height[i] = p[inside, 2].min(), p[inside, 2].max() - p[inside, 2].min()
    return bottom, height
