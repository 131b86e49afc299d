"""Overlay images: masks drawn from their run lengths at the overlay's size, as a full decode would draw them."""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from cm3d_pipeline.labeling.overlay import draw_overlay, overlay_image
from cm3d_pipeline.labeling.records import MASK_SCHEMA, decode_rle, encode_rle


def _mask_rows(masks: list[np.ndarray], boxes: list[list[float]], classes: list[str]) -> pa.Table:
    h, w = masks[0].shape
    rows = [{"scene": "s", "frame": 0, "camera": "CAM_FRONT", "image_width": w, "image_height": h,
             "x1": b[0], "y1": b[1], "x2": b[2], "y2": b[3], "class": c, "score": 0.9, "prompt": c, "source": "test",
             "segmenter": "test", "mask_rle": encode_rle(m).tolist(), "mask_area": int(m.sum())}
            for m, b, c in zip(masks, boxes, classes)]
    return pa.Table.from_pylist(rows, schema=MASK_SCHEMA)


def test_mask_overlay_equals_drawing_the_fully_decoded_masks() -> None:
    rng = np.random.default_rng(0)
    h, w = 900, 1600
    image = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    masks, boxes = [], []
    for x0, y0 in ((100, 400), (700, 350), (1300, 500)):
        m = np.zeros((h, w), bool)
        m[y0:y0 + 200, x0:x0 + 250] = True
        m &= rng.random((h, w)) < 0.9  # ragged, as a real segmenter's
        masks.append(m)
        boxes.append([x0, y0, x0 + 250, y0 + 200])
    table = _mask_rows(masks, boxes, ["car", "pedestrian", "truck"])
    drawn = overlay_image(image, table, "CAM_FRONT", with_masks=True)
    full = np.stack([decode_rle(np.asarray(r), h, w) for r in table.column("mask_rle").to_pylist()])
    reference = draw_overlay(image, np.array(boxes, float), ["car", "pedestrian", "truck"], np.full(3, 0.9), full)
    assert drawn.shape == (216, 384, 3)
    np.testing.assert_array_equal(drawn, reference)
    assert not np.array_equal(drawn, overlay_image(image, table, "CAM_FRONT", with_masks=False))  # the masks show
