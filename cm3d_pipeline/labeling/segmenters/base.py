"""The segmenter interface: one image and its boxes in, one boolean mask per box out."""

from __future__ import annotations

from abc import ABC, abstractmethod

import cv2
import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from cm3d_pipeline.labeling.records import MASK_SCHEMA, encode_rle


class SegmenterBackend(ABC):
    """A box-prompted segmenter backend ("sam", "grabcut", "box").

    Attributes:
        name: backend name written in the `segmenter` column.
        needs_pixels: False for backends that read only the image's shape (box masks): they are
            given a zero-copy stand-in of the image's shape instead of the decoded image.
    """

    name: str = ""
    needs_pixels: bool = True

    @abstractmethod
    def segment(self, image: NDArray, boxes: NDArray) -> NDArray:
        """Masks of the objects in `boxes`.

        Args:
            image: (H, W, 3) uint8 BGR, the stored image.
            boxes: (N, 4) float [x1, y1, x2, y2] pixels of that image.

        Returns:
            (N, H, W) bool, one mask per box (single-mask output).
        """


def blank_image(width: int, height: int) -> NDArray:
    """A read-only (height, width, 3) uint8 image of zeros that takes no memory (a broadcast view),
    the image `needs_pixels = False` segmenters are given."""
    return np.broadcast_to(np.zeros((1, 1, 3), dtype=np.uint8), (height, width, 3))


def box_masks(boxes: NDArray, height: int, width: int) -> NDArray:
    """(N, H, W) bool masks filling each box (pixel centres inside [x1, x2) x [y1, y2))."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    out = np.zeros((len(boxes), height, width), dtype=bool)
    for i, (x1, y1, x2, y2) in enumerate(boxes):
        c0, c1 = int(np.clip(np.round(x1), 0, width)), int(np.clip(np.round(x2), 0, width))
        r0, r1 = int(np.clip(np.round(y1), 0, height)), int(np.clip(np.round(y2), 0, height))
        out[i, r0:r1, c0:c1] = True
    return out


def erode_masks(masks: NDArray, iterations: int = 1, kernel_px: int = 3) -> NDArray:
    """Erode each mask with a kernel_px x kernel_px square, `iterations` times (0 = unchanged).

    Pixels outside the image count as background, so masks touching the border shrink there too.

    Args:
        masks: (N, H, W) bool.

    Returns:
        (N, H, W) bool, a new array.
    """
    masks = np.asarray(masks, dtype=bool)
    if iterations <= 0 or masks.size == 0:
        return masks.copy()
    kernel = np.ones((kernel_px, kernel_px), np.uint8)
    out = np.empty_like(masks)
    for i, m in enumerate(masks):
        out[i] = cv2.erode(m.astype(np.uint8), kernel, iterations=iterations, borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0
    return out


def masks_table(detections: pa.Table, masks: list[NDArray], segmenter: str) -> pa.Table:
    """MASK_SCHEMA rows: the detection rows plus segmenter name, RLE mask and mask area.

    Args:
        detections: DETECTION_SCHEMA rows, in the same order as `masks`.
        masks: one (H, W) bool mask per row, at the row's image size.
    """
    if len(masks) != detections.num_rows:
        raise ValueError(f"{detections.num_rows} detections but {len(masks)} masks")
    rles = [encode_rle(m).tolist() for m in masks]
    areas = [int(np.count_nonzero(m)) for m in masks]
    extra = {"segmenter": pa.array([segmenter] * len(masks), pa.string()),
             "mask_rle": pa.array(rles, pa.list_(pa.int32())), "mask_area": pa.array(areas, pa.int64())}
    columns = [detections.column(f.name) if f.name in detections.column_names else extra[f.name] for f in MASK_SCHEMA]
    return pa.Table.from_arrays(columns, schema=MASK_SCHEMA)
