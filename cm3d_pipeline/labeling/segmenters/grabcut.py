"""The offline default segmenter: OpenCV GrabCut initialised from the box, on a bounded crop.

Per box: crop the box plus a margin, rescale the crop so its longer side is `crop_px` (down for
large boxes, bounding the cost: ~12 ms per box at the default 80 px, ~165 ms at 256 px; up for small ones, which GrabCut
otherwise labels all background), run GrabCut in rectangle mode, map the foreground (definite +
probable) back and keep it inside the box. Dark objects on a dark road often come out nearly
empty: when GrabCut keeps less than `min_fill` of the box, the mask is the ellipse inscribed in
the box instead. Boxes smaller than `min_box_px` on a side get the box as mask.

Boxes are independent, and OpenCV releases the GIL inside grabCut, so an image's boxes run on
`threads` threads (default: every core); each box seeds its thread's OpenCV RNG (thread-local)
before GrabCut, so the masks are the same for any thread count.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.labeling.detectors.errors import BackendConfigError
from cm3d_pipeline.labeling.segmenters.base import SegmenterBackend, box_masks


class GrabCutSegmenter(SegmenterBackend):
    """GrabCut from a box.

    Args:
        crop_px: longer side of the rescaled crop GrabCut runs on.
        iterations: GrabCut iterations.
        margin: crop margin around the box as a fraction of its size (background samples).
        min_box_px: boxes with a side below this get the box as mask.
        min_fill: below this fraction of the box area, the GrabCut mask is replaced by the
            ellipse inscribed in the box.
        seed: OpenCV RNG seed set before each box (GrabCut's GMM init is random).
        threads: boxes segmented at once (0: one per core); the masks do not depend on it.
    """

    name = "grabcut"

    def __init__(self, *, crop_px: int = 80, iterations: int = 3, margin: float = 0.15,
                 min_box_px: int = 8, min_fill: float = 0.1, seed: int = 0, threads: int = 0) -> None:
        if crop_px < 16 or iterations < 1 or margin < 0 or not 0 <= min_fill < 1 or threads < 0:
            raise BackendConfigError(self.name, "crop_px/iterations/margin/min_fill/threads",
                                     (crop_px, iterations, margin, min_fill, threads),
                                     "crop_px >= 16, iterations >= 1, margin >= 0, min_fill in [0, 1), threads >= 0")
        self.threads = int(threads) or (os.cpu_count() or 1)
        self.crop_px, self.iterations, self.margin = int(crop_px), int(iterations), float(margin)
        self.min_box_px, self.min_fill, self.seed = int(min_box_px), float(min_fill), int(seed)

    def segment(self, image: NDArray, boxes: NDArray) -> NDArray:
        h, w = image.shape[:2]
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        out = box_masks(boxes, h, w)
        todo = [i for i, box in enumerate(boxes) if min(box[2] - box[0], box[3] - box[1]) >= self.min_box_px]
        if self.threads == 1 or len(todo) < 2:
            masks = [self._one(image, boxes[i], out[i]) for i in todo]
        else:
            with ThreadPoolExecutor(max_workers=min(self.threads, len(todo))) as pool:
                masks = list(pool.map(lambda i: self._one(image, boxes[i], out[i]), todo))
        for i, mask in zip(todo, masks):
            out[i] = mask
        return out

    def _one(self, image: NDArray, box: NDArray, inside: NDArray) -> NDArray:
        h, w = image.shape[:2]
        bw, bh = box[2] - box[0], box[3] - box[1]
        cx0 = int(max(0, np.floor(box[0] - self.margin * bw))); cy0 = int(max(0, np.floor(box[1] - self.margin * bh)))
        cx1 = int(min(w, np.ceil(box[2] + self.margin * bw))); cy1 = int(min(h, np.ceil(box[3] + self.margin * bh)))
        crop = image[cy0:cy1, cx0:cx1]
        scale = self.crop_px / max(crop.shape[:2])
        small = cv2.resize(crop, (max(1, round(crop.shape[1] * scale)), max(1, round(crop.shape[0] * scale))),
                           interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
        sh, sw = small.shape[:2]
        rx0, ry0 = int((box[0] - cx0) * scale), int((box[1] - cy0) * scale)
        rect = (rx0, ry0, max(1, min(sw - rx0, int(np.ceil(bw * scale)))), max(1, min(sh - ry0, int(np.ceil(bh * scale)))))
        mask = np.zeros((sh, sw), np.uint8)
        bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
        cv2.setRNGSeed(self.seed)
        try:
            cv2.grabCut(np.ascontiguousarray(small), mask, rect, bgd, fgd, self.iterations, cv2.GC_INIT_WITH_RECT)
        except cv2.error:
            # GrabCut cannot fit its colour models when the crop has no background or a single
            # colour; the box is then the best mask we have.
            return inside
        fg = ((mask == cv2.GC_FGD) | (mask == cv2.GC_PR_FGD)).astype(np.uint8)
        full = np.zeros((h, w), dtype=bool)
        full[cy0:cy1, cx0:cx1] = cv2.resize(fg, (cx1 - cx0, cy1 - cy0), interpolation=cv2.INTER_NEAREST) > 0
        full &= inside
        if np.count_nonzero(full) < self.min_fill * np.count_nonzero(inside):
            return inscribed_ellipse(box, h, w)
        return full


def inscribed_ellipse(box: NDArray, height: int, width: int) -> NDArray:
    """(H, W) bool mask of the ellipse inscribed in a pixel box [x1, y1, x2, y2] (evaluated on the box's window only)."""
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    ax, ay = max((box[2] - box[0]) / 2, 0.5), max((box[3] - box[1]) / 2, 0.5)
    x0 = min(width, max(0, int(np.floor(cx - ax))))
    y0 = min(height, max(0, int(np.floor(cy - ay))))
    x1, y1 = max(x0, min(width, int(np.ceil(cx + ax)) + 1)), max(y0, min(height, int(np.ceil(cy + ay)) + 1))
    out = np.zeros((height, width), dtype=bool)
    ys, xs = np.ogrid[y0:y1, x0:x1]
    out[y0:y1, x0:x1] = ((xs + 0.5 - cx) / ax) ** 2 + ((ys + 0.5 - cy) / ay) ** 2 <= 1.0
    return out
