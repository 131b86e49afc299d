"""Masks to point groups: which projected LiDAR points fall inside each 2D instance mask.

METHOD.md section 2 (Projection, Masks). Per camera, points are projected once (depth >
min_depth_m, inside the image); a mask collects the points whose pixel lies inside it (after a
square-kernel erosion when `erode_masks` is on). Masks arrive run-length encoded (column-major
runs starting with background, labeling/records.py) and are never decoded to a full image:

- Culling: a point can only be visible if its camera depth exceeds min_depth_m, one dot product
  with the camera's optical axis (with a tiny margin); only those points are projected, with the
  same float64 arithmetic as `points_to_pixels`, so pixels are bit-identical to projecting all.
- No erosion: the pixel (u, v) has column-major index u * H + v and lies inside the mask iff the
  run containing it is odd: one np.searchsorted into the cumulative run ends (exact, no image).
- Erosion (square kernel, cv2 semantics: anchor k // 2, constant-0 border): a pixel survives iff
  its whole window lies in the image and in the mask; each window column is a contiguous index
  range, inside iff one odd run covers it: one searchsorted per window column (3 for 3x3).

Pixel lookups use the mask's own image size: a 1024x576 mask of a 1600x900 camera is read at
u * 1024 / 1600. `mask_point_groups_full_decode` is the straightforward reference (full-image
decode, full projection) the fast path is tested against.
"""

from __future__ import annotations

import cv2
import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from cm3d_pipeline.labeling.config import LiftConfig
from cm3d_pipeline.labeling.records import decode_rle
from cm3d_pipeline.projection import T_camera_from_global, points_to_pixels
from cm3d_pipeline.sensors.records import CameraInfo


def rle_ends(runs: NDArray, height: int, width: int) -> NDArray:
    """(R,) int64 cumulative run ends (exclusive) of a column-major RLE.

    Raises:
        ValueError: runs do not sum to height * width.
    """
    ends = np.cumsum(np.asarray(runs, dtype=np.int64))
    total = int(ends[-1]) if len(ends) else 0
    if total != height * width:
        raise ValueError(f"RLE runs sum to {total}, expected {height} x {width} = {height * width}")
    return ends


def _erosion_window(kernel_px: int, iterations: int) -> tuple[int, int]:
    """Pixel offsets (lo, hi) of the square window a cv2 erosion takes the minimum over.

    cv2 anchors a k x k kernel at k // 2 and turns n iterations of a full rectangular kernel
    into one erosion with offsets -n * (k // 2) .. n * (k - 1 - k // 2), border pixels 0.
    """
    a = kernel_px // 2
    return -iterations * a, iterations * (kernel_px - 1 - a)


def _window_inside(ends: NDArray, u: NDArray, v: NDArray, height: int, width: int, window: tuple[int, int]) -> NDArray:
    """(P,) bool: the square window at offsets lo..hi around each pixel (u, v) lies in the image
    and entirely in the mask, i.e. the pixel survives the erosion. Per window column the pixels
    are contiguous in column-major order, so they are all foreground iff the run holding the
    top one is odd and ends below the bottom one: one searchsorted per window column."""
    lo, hi = window
    ok = (v + lo >= 0) & (v + hi < height) & (u + lo >= 0) & (u + hi < width)
    top = (u[None, :] + np.arange(lo, hi + 1)[:, None]) * height + (v + lo)[None, :]  # (window, P)
    k = np.searchsorted(ends, top, side="right")
    return ok & ((k % 2 == 1) & (ends[np.minimum(k, len(ends) - 1)] > top + (hi - lo))).all(axis=0)


def erode(mask: NDArray, kernel_px: int, iterations: int) -> NDArray:
    """Binary erosion with a kernel_px square kernel (cv2.erode, constant-0 border), dtype kept.

    Symmetric in the two axes, so eroding a transposed crop is the transposed erosion.
    """
    if iterations == 0 or mask.size == 0:
        return mask
    kernel = np.ones((kernel_px, kernel_px), np.uint8)
    out = cv2.erode(mask.astype(np.uint8, copy=False), kernel, iterations=iterations,
                    borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return out.astype(mask.dtype, copy=False)


def visible_pixels(points_global: NDArray, camera: CameraInfo, T_global_from_ego_at_camera: NDArray,
                   min_depth_m: float, *, abs_max: float | None = None) -> tuple[NDArray, NDArray]:
    """Indices (V,) of the points visible in a camera and their float64 pixels (V, 2).

    The same points and bit-identical pixels as `points_to_pixels(...)` restricted to `visible`,
    but only points in front of the camera (one dot product, conservative margin) are projected.
    abs_max: max |coordinate| of the points, when the caller already has it (one per frame).
    """
    pts = np.asarray(points_global, dtype=np.float64)[:, :3]
    T = T_camera_from_global(camera, T_global_from_ego_at_camera)
    depth = pts @ T[2, :3] + T[2, 3]
    # points_to_pixels' matmul sums the same 3 products, perhaps in another order or with FMA:
    # the two depths differ by a few ulps of the largest term; the margin is far above that.
    if abs_max is None:
        abs_max = float(np.abs(pts).max(initial=0.0))
    scale = abs_max * float(np.abs(T[2, :3]).sum()) + abs(float(T[2, 3])) + 1.0
    front = np.flatnonzero(depth > min_depth_m - 1e-9 * scale)
    uv, _, vis = points_to_pixels(np.take(pts, front, axis=0), camera, T_global_from_ego_at_camera, min_depth_m=min_depth_m)
    return front[vis], uv[vis]


def _mask_rows(masks: pa.Table) -> tuple[list[int], list[int], NDArray, NDArray]:
    """Heights, widths, and the RLE values + per-row offsets of a MASK_SCHEMA table."""
    rle = masks.column("mask_rle").combine_chunks()
    offsets = rle.offsets.to_numpy(zero_copy_only=False).astype(np.int64)
    values = rle.values.to_numpy(zero_copy_only=False)
    return masks.column("image_height").to_pylist(), masks.column("image_width").to_pylist(), values, offsets


def _verdict(group: NDArray, config: LiftConfig) -> tuple[NDArray | None, str]:
    if len(group) == 0:
        return None, "no_points"
    if len(group) < config.min_points:
        return None, "too_few_points"
    return group, ""


def mask_point_groups(
    masks: pa.Table,
    points_global: NDArray,
    cameras: dict[str, CameraInfo],
    poses_at_camera: dict[str, NDArray],
    config: LiftConfig,
) -> tuple[list[NDArray | None], list[str]]:
    """Per mask row, the indices of points whose pixel lies in the (eroded) mask.

    Args:
        masks: MASK_SCHEMA rows.
        points_global: (N, 3) float64, global frame.
        cameras: calibration per camera; poses_at_camera: ego pose at each image's time.
        config: min depth, erosion and min_points.

    Returns:
        groups: per row, an ascending int64 index array, or None when the mask gets no box;
        reasons: per row, "" or why it got none ("camera_missing", "no_points", "too_few_points").

    Raises:
        ValueError: a mask's runs do not sum to its image_height * image_width.
    """
    n = masks.num_rows
    groups: list[NDArray | None] = [None] * n
    reasons = [""] * n
    cams = masks.column("camera").to_pylist()
    heights, widths, values, offsets = _mask_rows(masks)
    pts = np.asarray(points_global, dtype=np.float64)[:, :3]
    abs_max = float(np.abs(pts).max(initial=0.0))
    erode_on = config.erode_masks and config.erosion_iterations > 0 and config.erosion_kernel_px > 1
    window = _erosion_window(config.erosion_kernel_px, config.erosion_iterations)
    for cam in sorted(set(cams)):
        rows = [i for i, c in enumerate(cams) if c == cam]
        if cam not in cameras or cam not in poses_at_camera:
            for i in rows:
                reasons[i] = "camera_missing"
            continue
        info = cameras[cam]
        idx, uv = visible_pixels(pts, info, poses_at_camera[cam], config.min_depth_m, abs_max=abs_max)
        pixels: dict[tuple[int, int], tuple[NDArray, NDArray, NDArray]] = {}  # (h, w) -> u, v, index
        for i in rows:
            h, w = int(heights[i]), int(widths[i])
            ends = rle_ends(values[offsets[i]:offsets[i + 1]], h, w)
            if (h, w) not in pixels:
                u = np.clip(np.floor(uv[:, 0] * (w / info.width)).astype(np.int64), 0, w - 1)
                v = np.clip(np.floor(uv[:, 1] * (h / info.height)).astype(np.int64), 0, h - 1)
                pixels[(h, w)] = u, v, u * h + v  # column-major pixel index
            u, v, lin = pixels[(h, w)]
            # Foreground lies in [end of run 0, end of the last odd run): prefilter on that span.
            last = len(ends) - 1 - (len(ends) % 2)
            cand = np.flatnonzero((lin >= ends[0]) & (lin < ends[last])) if last > 0 else np.zeros(0, np.int64)
            # Inside iff the run holding the pixel is odd ("right" skips empty runs correctly).
            hit = cand[np.searchsorted(ends, lin[cand], side="right") % 2 == 1]
            if erode_on:
                hit = hit[_window_inside(ends, u[hit], v[hit], h, w, window)]
            groups[i], reasons[i] = _verdict(idx[hit], config)
    return groups, reasons


def mask_point_groups_full_decode(
    masks: pa.Table,
    points_global: NDArray,
    cameras: dict[str, CameraInfo],
    poses_at_camera: dict[str, NDArray],
    config: LiftConfig,
) -> tuple[list[NDArray | None], list[str]]:
    """The straightforward reference of mask_point_groups: project every point into the camera
    of each mask, decode the mask to a full H x W image, erode it, look the pixels up. Same
    contract and results; for tests and the benchmark's reference figure."""
    n = masks.num_rows
    groups: list[NDArray | None] = [None] * n
    reasons = [""] * n
    for i, cam in enumerate(masks.column("camera").to_pylist()):
        if cam not in cameras or cam not in poses_at_camera:
            reasons[i] = "camera_missing"
            continue
        info = cameras[cam]
        h, w = int(masks.column("image_height")[i].as_py()), int(masks.column("image_width")[i].as_py())
        mask = decode_rle(np.asarray(masks.column("mask_rle")[i].as_py(), dtype=np.int64), h, w)
        if config.erode_masks:
            mask = erode(mask, config.erosion_kernel_px, config.erosion_iterations)
        uv, _, visible = points_to_pixels(points_global, info, poses_at_camera[cam], min_depth_m=config.min_depth_m)
        idx = np.flatnonzero(visible)
        u = np.clip(np.floor(uv[idx, 0] * (w / info.width)).astype(np.int64), 0, w - 1)
        v = np.clip(np.floor(uv[idx, 1] * (h / info.height)).astype(np.int64), 0, h - 1)
        groups[i], reasons[i] = _verdict(idx[mask[v, u]], config)
    return groups, reasons


_EDGE_PX = 2.0  # a box this close to the image's top or bottom edge is cut off: its height says nothing


def keep_box_depth(groups: list[NDArray | None], masks: pa.Table, points_global: NDArray, cameras: dict[str, CameraInfo],
                   poses_at_camera: dict[str, NDArray], max_heights_m: NDArray, tolerance: float
                   ) -> tuple[list[NDArray | None], list[str]]:
    """Each group's points no deeper than its 2D box allows, so that a mask's background (seen
    through gaps, past the object's edges) does not pull the box away.

    A box h pixels high around an object at most H metres tall lies no deeper than fy * H / h
    (pinhole; a box around the visible part only is shorter, which allows more depth, never less).
    A group keeps the points whose camera depth is at most fy * H / h * (1 + tolerance) (the
    tolerance absorbs the 2D box's own error); with none left it is dropped (reason
    "no_points_at_box_depth"). A box cut off by the image's top or bottom edge, and a row whose
    class has no height (NaN), keep their group.

    Args:
        groups: mask_point_groups' groups (indices into points_global, or None).
        max_heights_m: (R,) the tallest plausible height of each mask row's class.
    """
    out, reasons = list(groups), [""] * len(groups)
    pts = np.asarray(points_global, dtype=np.float64)[:, :3]
    cams = masks.column("camera").to_pylist()
    cols = masks.select(["y1", "y2", "image_height"]).to_pydict()
    depth_rows = {c: T_camera_from_global(cameras[c], poses_at_camera[c])[2] for c in set(cams)
                  if c in cameras and c in poses_at_camera}  # one transform per camera, not per mask
    for i, group in enumerate(groups):
        if group is None or cams[i] not in depth_rows or not np.isfinite(max_heights_m[i]):
            continue
        info, h_img = cameras[cams[i]], float(cols["image_height"][i])
        y1, y2 = float(cols["y1"][i]), float(cols["y2"][i])
        if y1 <= _EDGE_PX or y2 >= h_img - _EDGE_PX or y2 - y1 <= 0:
            continue
        fy = float(info.K[1, 1]) * h_img / info.height
        row = depth_rows[cams[i]]
        near = pts[group] @ row[:3] + row[3] <= fy * float(max_heights_m[i]) / (y2 - y1) * (1 + tolerance)
        if not near.any():
            out[i], reasons[i] = None, "no_points_at_box_depth"
        else:
            out[i] = group[near]
    return out, reasons
