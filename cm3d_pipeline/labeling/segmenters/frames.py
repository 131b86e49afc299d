"""Segment the stored detections of keyframes: one mask table (MASK_SCHEMA) per keyframe."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from numpy.typing import NDArray

from cm3d_pipeline.errors import Cm3dError
from cm3d_pipeline.labeling.detectors.frames import camera_views
from cm3d_pipeline.labeling.segmenters.base import SegmenterBackend, blank_image, erode_masks, masks_table
from cm3d_pipeline.sensors.reader import SceneLog


def detection_boxes(table: pa.Table) -> NDArray:
    """(N, 4) float64 [x1, y1, x2, y2] of DETECTION_SCHEMA rows."""
    return np.stack([table.column(c).to_numpy() for c in ("x1", "y1", "x2", "y2")], axis=1).reshape(-1, 4)


def segment_frame_detections(log: SceneLog, index: int, detections: pa.Table, segmenter: SegmenterBackend, *,
                             erosion_iterations: int = 0, erosion_kernel_px: int = 3) -> tuple[pa.Table, dict[str, tuple[NDArray | None, NDArray]]]:
    """Masks of one keyframe's detections, in the detections' row order.

    Args:
        detections: the keyframe's DETECTION_SCHEMA rows.
        erosion_iterations, erosion_kernel_px: mask erosion after segmentation (erode_masks); the
            pipeline stores masks uneroded (0) and erodes once when lifting (LiftConfig.erode_masks).

    Returns:
        the MASK_SCHEMA table and, per camera with detections, (image BGR, (N, H, W)
        masks) for overlays; the image is None when the segmenter needs no pixels (its images
        are not decoded).

    Raises:
        Cm3dError: a detection names a camera the keyframe has no image for, or its stored image
            size differs from the image's.
    """
    cams = list(dict.fromkeys(detections.column("camera").to_pylist()))
    views = {v.camera: v for v in camera_views(log, index, cams, decode=segmenter.needs_pixels, instances=False)} if cams else {}
    masks: list[NDArray | None] = [None] * detections.num_rows
    per_camera: dict[str, tuple[NDArray | None, NDArray]] = {}
    for cam in cams:
        if cam not in views:
            raise Cm3dError(f"scene {log.name}, keyframe {index}: detections for camera {cam}, which has no image there")
        rows = np.flatnonzero(pc.equal(detections.column("camera"), cam).to_numpy(zero_copy_only=False))
        sub = detections.take(pa.array(rows))
        view = views[cam]
        if (int(sub.column("image_width")[0].as_py()), int(sub.column("image_height")[0].as_py())) != view.size:
            raise Cm3dError(f"scene {log.name}, keyframe {index}, camera {cam}: detections are for a "
                            f"{sub.column('image_width')[0]}x{sub.column('image_height')[0]} image, the log's is {view.size}")
        image = view.image if view.image is not None else blank_image(*view.size)
        cam_masks = segmenter.segment(image, detection_boxes(sub))
        if erosion_iterations > 0:
            cam_masks = erode_masks(cam_masks, erosion_iterations, erosion_kernel_px)
        per_camera[cam] = (view.image, cam_masks)
        for r, m in zip(rows, cam_masks):
            masks[r] = m
    return masks_table(detections, [m for m in masks if m is not None], segmenter.name), per_camera


def segment_keyframes(log: SceneLog, detections: Mapping[int, pa.Table], segmenter: SegmenterBackend, *,
                      erosion_iterations: int = 0, erosion_kernel_px: int = 3) -> dict[int, pa.Table]:
    """MASK_SCHEMA tables of several keyframes of one log, keyed by keyframe index."""
    return {i: segment_frame_detections(log, i, t, segmenter, erosion_iterations=erosion_iterations,
                                        erosion_kernel_px=erosion_kernel_px)[0]
            for i, t in detections.items()}
