"""Per-frame summaries of 2D results for metadata: counts per class and camera, overlay images
(masks and boxes on one camera) as PNG data URIs."""

from __future__ import annotations

import base64
from collections import Counter
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from numpy.typing import NDArray

from cm3d_pipeline.classes import CLASS_INDEX
from cm3d_pipeline.labeling.records import decode_rle_nearest

PREFERRED_CAMERA = "CAM_FRONT"
OVERLAY_WIDTH_PX = 384  # the per-frame overlay PNG's width
# One BGR colour per class, in CLASSES order (distinct hues).
_COLOURS = np.array([[255, 128, 0], [0, 128, 255], [0, 255, 255], [128, 0, 255], [0, 200, 100],
                     [0, 0, 255], [255, 0, 255], [255, 255, 0], [0, 165, 255], [200, 200, 200]], dtype=np.uint8)


def class_colour(cls: str) -> tuple[int, int, int]:
    """The BGR colour of a class (grey for unknown names)."""
    c = _COLOURS[CLASS_INDEX[cls]] if cls in CLASS_INDEX else np.array([128, 128, 128])
    return int(c[0]), int(c[1]), int(c[2])


def draw_overlay(image: NDArray, boxes: NDArray, classes: Sequence[str], scores: NDArray | None = None,
                 masks: NDArray | None = None, *, width_px: int = OVERLAY_WIDTH_PX, alpha: float = 0.5, label_min_score: float = 0.3) -> NDArray:
    """Masks tinted by class, boxes and labels drawn on a downscaled copy of the image.

    Args:
        image: (H, W, 3) uint8 BGR.
        boxes: (N, 4) float pixels of `image`.
        classes: N class names.
        scores: (N,) scores shown beside the class, or None.
        masks: (N, H, W) bool, or None for boxes only; masks already at the output size (as
            `overlay_image` decodes them) are drawn as they are.
        width_px: output width (height keeps the aspect ratio).
        label_min_score: boxes scoring below this are drawn without a label.

    Returns:
        (h, width_px, 3) uint8 BGR.
    """
    h, w = image.shape[:2]
    s = width_px / w
    out_h, _ = _overlay_size(h, w, width_px)
    out = cv2.resize(image, (width_px, out_h), interpolation=cv2.INTER_AREA)
    if masks is not None and len(masks):
        for m, cls in zip(masks, classes):
            small = m if m.shape == out.shape[:2] else cv2.resize(m.astype(np.uint8), (out.shape[1], out.shape[0]), interpolation=cv2.INTER_NEAREST) > 0
            out[small] = ((1 - alpha) * out[small] + alpha * np.array(class_colour(cls))).astype(np.uint8)
    for i, (box, cls) in enumerate(zip(np.asarray(boxes).reshape(-1, 4), classes)):
        x1, y1, x2, y2 = (int(round(v * s)) for v in box)
        cv2.rectangle(out, (x1, y1), (x2, y2), class_colour(cls), 1)
        if scores is not None and float(scores[i]) < label_min_score:
            continue  # many weak boxes: labels would hide the image
        label = cls if scores is None else f"{cls} {float(scores[i]):.2f}"
        cv2.putText(out, label, (x1, max(8, y1 - 2)), cv2.FONT_HERSHEY_SIMPLEX, 0.3, class_colour(cls), 1, cv2.LINE_AA)
    return out


def png_bytes(image: NDArray) -> bytes:
    """PNG encoding of a BGR uint8 image."""
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def markdown_image(image: NDArray, title: str) -> str:
    """Markdown embedding `image` as a PNG data URI (renders in the Dagster UI's metadata panel)."""
    data = base64.b64encode(png_bytes(image)).decode("ascii")
    return f"**{title}**\n\n![{title}](data:image/png;base64,{data})"



def counts(table: pa.Table) -> dict[str, Any]:
    """{"boxes": N, "per_class": {class: n}, "per_camera": {camera: n}} of 2D result rows."""
    return {"boxes": table.num_rows,
            "per_class": dict(sorted(Counter(table.column("class").to_pylist()).items())),
            "per_camera": dict(sorted(Counter(table.column("camera").to_pylist()).items()))}


def overlay_camera(table: pa.Table) -> str | None:
    """The camera to draw: CAM_FRONT when it has boxes, else the one with most boxes, else None."""
    per_camera = Counter(table.column("camera").to_pylist())
    if not per_camera:
        return None
    return PREFERRED_CAMERA if per_camera.get(PREFERRED_CAMERA) else per_camera.most_common(1)[0][0]


def overlay_image(image: NDArray, table: pa.Table, camera: str, *, with_masks: bool) -> NDArray:
    """One camera's image with its boxes (and masks when `with_masks`) drawn, BGR uint8."""
    rows = table.filter(pc.equal(table.column("camera"), camera))
    boxes = np.stack([rows.column(c).to_numpy() for c in ("x1", "y1", "x2", "y2")], axis=1).reshape(-1, 4)
    masks = None
    if with_masks and rows.num_rows:
        h, w = image.shape[:2]
        out_h, out_w = _overlay_size(h, w, OVERLAY_WIDTH_PX)
        masks = np.stack([decode_rle_nearest(np.asarray(r), h, w, out_h, out_w) for r in rows.column("mask_rle").to_pylist()])
    return draw_overlay(image, boxes, rows.column("class").to_pylist(), rows.column("score").to_numpy(), masks,
                        width_px=OVERLAY_WIDTH_PX)


def _overlay_size(height: int, width: int, width_px: int) -> tuple[int, int]:
    """(height, width) of an overlay `width_px` wide, aspect kept."""
    return max(1, round(height * width_px / width)), width_px


def thumbnail(image: NDArray, max_width: int = 320) -> NDArray:
    """`image` shrunk to at most `max_width` pixels wide (aspect kept), for embedding in metadata."""
    h, w = image.shape[:2]
    if w <= max_width:
        return image
    return cv2.resize(image, (max_width, max(1, round(h * max_width / w))), interpolation=cv2.INTER_AREA)


def overlay_markdown(image: NDArray, table: pa.Table, camera: str, *, with_masks: bool, title: str) -> str:
    """Markdown with a PNG data URI of one camera's boxes (and masks when `with_masks`)."""
    drawn = overlay_image(image, table, camera, with_masks=with_masks)
    rows = int(pc.sum(pc.equal(table.column("camera"), camera)).as_py() or 0)
    return markdown_image(drawn, f"{title} ({camera}, {rows} boxes)")
