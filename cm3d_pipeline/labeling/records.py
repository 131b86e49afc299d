"""Arrow schemas of the 2D stage outputs and run-length encoding of masks.

camera_detections: one row per 2D box; camera_masks: the same rows plus the instance mask,
run-length encoded (column-major runs starting with background, as COCO's uncompressed RLE)
at the image size stored in the row. Pixel boxes are [x1, y1, x2, y2] in the stored image's
pixels (x right, y down), for the image size in `image_width`/`image_height`.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

DETECTION_FIELDS = [
    ("scene", pa.string()),
    ("frame", pa.int32()),
    ("camera", pa.string()),
    ("image_width", pa.int32()),
    ("image_height", pa.int32()),
    ("x1", pa.float64()),
    ("y1", pa.float64()),
    ("x2", pa.float64()),
    ("y2", pa.float64()),
    ("class", pa.string()),  # one of the 10 classes
    ("score", pa.float64()),  # the detector's raw float score
    ("prompt", pa.string()),  # the prompt phrase or source label that produced the box
    ("source", pa.string()),  # backend name, e.g. "coco-ssd", "oracle"
]
DETECTION_SCHEMA = pa.schema(DETECTION_FIELDS)
MASK_SCHEMA = pa.schema(DETECTION_FIELDS + [("segmenter", pa.string()), ("mask_rle", pa.list_(pa.int32())), ("mask_area", pa.int64())])


def encode_rle(mask: NDArray) -> NDArray:
    """Uncompressed RLE of a boolean (H, W) mask: run lengths in column-major order, first run = background.

    Returns:
        int32 array of run lengths summing to H * W.
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.size == 0:
        return np.zeros(1, dtype=np.int32)
    height, width = mask.shape
    # Only the columns from the first to the last with a pixel are scanned: the columns outside
    # are background, added to the first and last runs (17x faster for a car in a 1600x900 image).
    cols = np.flatnonzero(mask.any(axis=0))
    if cols.size == 0:
        return np.array([height * width], dtype=np.int32)
    c0, c1 = int(cols[0]), int(cols[-1]) + 1
    flat = np.ascontiguousarray(mask[:, c0:c1].T).reshape(-1)
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    runs = np.diff(np.concatenate([[0], change, [flat.size]]))
    if flat[0]:
        runs = np.concatenate([[0], runs])
    runs[0] += c0 * height
    after = (width - c1) * height
    if after:
        runs = np.concatenate([runs, [after]]) if flat[-1] else np.concatenate([runs[:-1], [runs[-1] + after]])
    return runs.astype(np.int32)


def decode_rle(runs: NDArray, height: int, width: int) -> NDArray:
    """Inverse of encode_rle: a boolean (height, width) mask.

    Raises:
        ValueError: the runs do not sum to height * width.
    """
    runs = _checked_runs(runs, height, width)
    values = np.zeros(len(runs), dtype=bool)
    values[1::2] = True
    flat = np.repeat(values, runs)
    return flat.reshape((height, width), order="F")


def decode_rle_nearest(runs: NDArray, height: int, width: int, out_height: int, out_width: int) -> NDArray:
    """The (out_height, out_width) boolean mask that nearest-neighbour resizing decode_rle's would give
    (cv2.INTER_NEAREST: source pixel floor(i * size / out_size)), without decoding the full mask.

    Only the sampled pixels are looked up among the run boundaries, so a 1600x900 mask shrunk for an
    overlay costs a few thousand binary searches instead of 1.4 million pixels.

    Raises:
        ValueError: the runs do not sum to height * width.
    """
    runs = _checked_runs(runs, height, width)
    rows = (np.arange(out_height) * height) // out_height
    cols = (np.arange(out_width) * width) // out_width
    linear = cols[None, :] * height + rows[:, None]  # column-major index of each sampled pixel
    run_index = np.searchsorted(np.cumsum(runs), linear, side="right")
    return (run_index % 2) == 1


def _checked_runs(runs: NDArray, height: int, width: int) -> NDArray:
    """int64 run lengths, checked to cover a (height, width) mask exactly."""
    runs = np.asarray(runs, dtype=np.int64)
    if runs.sum() != height * width:
        raise ValueError(f"RLE runs sum to {int(runs.sum())}, expected {height} x {width} = {height * width}")
    return runs
