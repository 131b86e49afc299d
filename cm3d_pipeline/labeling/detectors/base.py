"""The 2D detector interface: camera views in, class-labelled pixel boxes out.

Every backend returns boxes in the pixels of the image as stored in the log (the image given
in `CameraView.image`), whatever size it resized to internally.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from cm3d_pipeline.classes import CLASSES
from cm3d_pipeline.labeling.detectors.nms import classwise_nms
from cm3d_pipeline.sensors.records import CameraInfo


@dataclass(frozen=True)
class CameraView:
    """One camera image of one keyframe, with what non-image backends (the oracle) need.

    Attributes:
        scene, frame, camera: where the image comes from (frame = keyframe index).
        image: (H, W, 3) uint8 BGR, the stored image size; None for backends that need no pixels
            (`needs_pixels` False), which read `size` only.
        info: the camera's calibration for that size.
        T_global_from_ego: (4, 4) float64 ego pose at the image timestamp.
        annotations: ground-truth boxes (BOX_SCHEMA, global frame), or None when the log has none.
        instance_ids: (H, W) uint16 instance image of synthetic logs (0 = background), or None.
    """

    scene: str
    frame: int
    camera: str
    image: NDArray | None
    info: CameraInfo
    T_global_from_ego: NDArray
    annotations: pa.Table | None = None
    instance_ids: NDArray | None = None

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the stored image in pixels (the calibration's, which the log reader checked)."""
        if self.image is not None:
            return int(self.image.shape[1]), int(self.image.shape[0])
        return int(self.info.width), int(self.info.height)


@dataclass(frozen=True)
class Detections:
    """The boxes a detector found in one image.

    Attributes:
        boxes: (N, 4) float64 [x1, y1, x2, y2] in the stored image's pixels.
        classes: N class names (one of the 10 classes).
        scores: (N,) float64 raw detector scores (not rounded).
        prompts: N prompt phrases or source labels that produced each box.
    """

    boxes: NDArray
    classes: tuple[str, ...]
    scores: NDArray
    prompts: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        n = len(np.asarray(self.boxes).reshape(-1, 4))
        if len(self.classes) != n or len(np.asarray(self.scores)) != n or (self.prompts and len(self.prompts) != n):
            raise ValueError(f"Detections: {n} boxes but {len(self.classes)} classes, {len(self.scores)} scores, {len(self.prompts)} prompts")

    def __len__(self) -> int:
        return len(self.classes)

    @staticmethod
    def empty() -> "Detections":
        return Detections(np.zeros((0, 4)), (), np.zeros(0), ())

    def select(self, idx: NDArray) -> "Detections":
        """The detections at integer indices `idx`, in that order."""
        idx = np.asarray(idx, dtype=np.int64)
        prompts = tuple(self.prompts[i] for i in idx) if self.prompts else tuple("" for _ in idx)
        return Detections(np.asarray(self.boxes).reshape(-1, 4)[idx], tuple(self.classes[i] for i in idx),
                          np.asarray(self.scores)[idx], prompts)


class DetectorBackend(ABC):
    """A 2D detector backend. Subclasses set `name` and `blind_classes`.

    Attributes:
        name: backend name written in the `source` column ("coco-ssd", "oracle", ...).
        blind_classes: classes this backend can never output (e.g. COCO has no traffic cones).
        is_oracle: True for backends that read ground truth; never report them as a detector.
        needs_pixels: False for backends that never read `CameraView.image` (the oracle): their
            views are built without decoding the images.
    """

    name: str = ""
    blind_classes: tuple[str, ...] = ()
    is_oracle: bool = False
    needs_pixels: bool = True

    @abstractmethod
    def detect(self, views: Sequence[CameraView]) -> list[Detections]:
        """Detect objects in a batch of camera images; one Detections per view, same order."""


def scale_intrinsics(K: NDArray, scale_x: float, scale_y: float) -> NDArray:
    """Intrinsics of an image resized by (scale_x, scale_y); K[2, 2] stays 1 (METHOD.md section 2)."""
    out = np.array(K, dtype=np.float64, copy=True)
    out[0, :] *= scale_x
    out[1, :] *= scale_y
    out[2, :] = [0.0, 0.0, 1.0]
    return out


def resize_for_detection(image: NDArray, max_size: tuple[int, int] | None) -> tuple[NDArray, float, float]:
    """Shrink an image to fit within (width, height) keeping its aspect ratio; never enlarge.

    1600x900 with (1024, 576) gives 1024x576 (scale 0.64, METHOD.md section 2); a 320x180
    synthetic image stays as it is.

    Returns:
        the image to detect on and (scale_x, scale_y) = new size / old size; boxes found in it
        map back to stored pixels by dividing x by scale_x and y by scale_y.
    """
    h, w = image.shape[:2]
    scale = 1.0 if max_size is None else min(1.0, max_size[0] / w, max_size[1] / h)
    if scale >= 1.0:
        return image, 1.0, 1.0
    new_w, new_h = max(1, round(w * scale)), max(1, round(h * scale))
    resized = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_AREA)
    return resized, new_w / w, new_h / h


class ImageDetector(DetectorBackend):
    """A detector that only looks at pixels: resize, detect, map back, threshold, class-wise NMS.

    Subclasses implement `_detect_images` on resized images; this class keeps boxes with
    score >= score_threshold, runs NMS per class at `nms_iou` and returns stored-image pixels.
    """

    def __init__(self, *, score_threshold: float = 0.10, nms_iou: float = 0.75,
                 resize: tuple[int, int] | None = (1024, 576)) -> None:
        self.score_threshold = float(score_threshold)
        self.nms_iou = float(nms_iou)
        self.resize = tuple(resize) if resize else None

    @abstractmethod
    def _detect_images(self, images: list[NDArray]) -> list[Detections]:
        """Raw detections (any score) in the pixels of each given (resized) BGR image."""

    def detect(self, views: Sequence[CameraView]) -> list[Detections]:
        resized = [resize_for_detection(v.image, self.resize) for v in views]
        raw = self._detect_images([r[0] for r in resized]) if views else []
        out = []
        for view, (_, sx, sy), dets in zip(views, resized, raw):
            boxes = np.asarray(dets.boxes, dtype=np.float64).reshape(-1, 4) / np.array([sx, sy, sx, sy])
            w, h = view.size
            boxes = np.clip(boxes, 0.0, [w, h, w, h])
            dets = Detections(boxes, dets.classes, np.asarray(dets.scores, dtype=np.float64), dets.prompts)
            keep = np.flatnonzero((dets.scores >= self.score_threshold) & (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1]))
            dets = dets.select(keep)
            out.append(dets.select(classwise_nms(dets.boxes, dets.scores, dets.classes, self.nms_iou)))
        return out


def detections_table(views: Sequence[CameraView], detections: Sequence[Detections], source: str) -> pa.Table:
    """DETECTION_SCHEMA rows of a batch of views and their detections, in view then score order."""
    from cm3d_pipeline.labeling.records import DETECTION_SCHEMA

    cols: dict[str, list] = {f.name: [] for f in DETECTION_SCHEMA}
    for view, dets in zip(views, detections):
        w, h = view.size
        for i in range(len(dets)):
            x1, y1, x2, y2 = (float(v) for v in np.asarray(dets.boxes)[i])
            row = {"scene": view.scene, "frame": view.frame, "camera": view.camera, "image_width": w, "image_height": h,
                   "x1": x1, "y1": y1, "x2": x2, "y2": y2, "class": dets.classes[i], "score": float(dets.scores[i]),
                   "prompt": dets.prompts[i] if dets.prompts else "", "source": source}
            for k, v in row.items():
                cols[k].append(v)
    return pa.Table.from_pydict(cols, schema=DETECTION_SCHEMA)


def blind_classes_of(visible: Sequence[str]) -> tuple[str, ...]:
    """The classes (of the 10) not in `visible`, in the canonical order."""
    return tuple(c for c in CLASSES if c not in set(visible))
