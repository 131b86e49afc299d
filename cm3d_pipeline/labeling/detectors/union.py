"""Several offline image detectors as one: the pooled default (coco-ssd + yolov4-tiny)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.labeling.detectors.base import Detections, ImageDetector


class UnionDetector(ImageDetector):
    """Several offline image detectors on the same (resized) images, their boxes pooled before one
    threshold and class-wise NMS: recall of the one, precision of the other where both agree.

    Args:
        members: the detectors; their own thresholds apply first, their resize is not used.
        score_threshold, nms_iou, resize: see ImageDetector.
    """

    def __init__(self, members: list[ImageDetector], *, score_threshold: float = 0.10, nms_iou: float = 0.75,
                 resize: tuple[int, int] | None = None) -> None:
        super().__init__(score_threshold=score_threshold, nms_iou=nms_iou, resize=resize)
        self.members = list(members)
        self.name = "+".join(m.name for m in self.members)
        self.blind_classes = tuple(c for c in self.members[0].blind_classes if all(c in m.blind_classes for m in self.members))

    def _detect_images(self, images: list[NDArray]) -> list[Detections]:
        found = [m._detect_images(images) for m in self.members]
        out = []
        for per_image in zip(*found):
            boxes = np.concatenate([d.boxes.reshape(-1, 4) for d in per_image])
            classes = tuple(c for d in per_image for c in d.classes)
            scores = np.concatenate([np.asarray(d.scores, dtype=np.float64) for d in per_image])
            prompts = tuple(p for d in per_image for p in (d.prompts or ("",) * len(d)))
            out.append(Detections(boxes, classes, scores, prompts))
        return out
