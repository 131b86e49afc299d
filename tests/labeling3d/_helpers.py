"""Test helpers: exact MASK_SCHEMA rows from synthetic instance images (labeling.instance_masks), GT-box point groups."""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from cm3d_pipeline.boxes import points_in_boxes
from cm3d_pipeline.labeling.instance_masks import instance_masks
from cm3d_pipeline.labeling.records import MASK_SCHEMA, encode_rle
from cm3d_pipeline.sensors.reader import SceneLog
from cm3d_pipeline.sensors.records import Keyframe


def exact_masks(log: SceneLog, frame: Keyframe, *, min_pixels: int = 30) -> pa.Table:
    """One MASK_SCHEMA row per annotated instance visible in each camera (score 1; prompt = GT track id)."""
    return instance_masks(log, frame, min_pixels=min_pixels)


def gt_point_groups(points_global: np.ndarray, gt: pa.Table, *, min_points: int = 1) -> tuple[list[np.ndarray], list[int]]:
    """Indices of the points inside each GT box, and which GT rows have at least min_points."""
    centre = np.stack([gt.column(c).to_numpy() for c in ("x", "y", "z")], 1)
    lwh = np.stack([gt.column(c).to_numpy() for c in ("length", "width", "height")], 1)
    inside = points_in_boxes(points_global, centre, lwh, gt.column("yaw").to_numpy())
    groups, rows = [], []
    for b in range(len(centre)):
        g = np.flatnonzero(inside[b])
        if len(g) >= min_points:
            groups.append(g)
            rows.append(b)
    return groups, rows


def projected_gt_masks(frame: Keyframe, cameras: list[str], *, classes: tuple[str, ...] | None = None) -> pa.Table:
    """MASK_SCHEMA rows from GT boxes projected into cameras (convex hull of the visible corners).

    Stand-in masks for real logs without an offline segmenter: no occlusion handling, so a
    box hidden behind another still gets a mask.
    """
    import cv2

    from cm3d_pipeline.boxes import box_corners
    from cm3d_pipeline.projection import points_to_pixels

    gt = frame.annotations
    rows: dict[str, list] = {f.name: [] for f in MASK_SCHEMA}
    centre = np.stack([gt.column(c).to_numpy() for c in ("x", "y", "z")], 1)
    lwh = np.stack([gt.column(c).to_numpy() for c in ("length", "width", "height")], 1)
    corners = box_corners(centre, lwh, gt.column("yaw").to_numpy())
    for cam in cameras:
        info = frame.cameras[cam]
        for b, name in enumerate(gt.column("class").to_pylist()):
            if classes is not None and name not in classes:
                continue
            uv, _, vis = points_to_pixels(corners[b], info, frame.T_global_from_ego_at_camera[cam], min_depth_m=1.0)
            if vis.sum() < 8:
                continue
            mask = np.zeros((info.height, info.width), np.uint8)
            cv2.fillConvexPoly(mask, cv2.convexHull(uv.astype(np.int32)), 1)
            mask = mask.astype(bool)
            vv, uu = np.nonzero(mask)
            values = dict(scene=frame.scene, frame=frame.index, camera=cam, image_width=info.width, image_height=info.height,
                          x1=float(uu.min()), y1=float(vv.min()), x2=float(uu.max() + 1), y2=float(vv.max() + 1), score=1.0,
                          prompt=gt.column("track_id")[b].as_py(), source="projected_gt", segmenter="hull",
                          mask_rle=encode_rle(mask).tolist(), mask_area=int(mask.sum()))
            values["class"] = name
            for key in rows:
                rows[key].append(values[key])
    return pa.table(rows, schema=MASK_SCHEMA)
