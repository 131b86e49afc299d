"""The 2D backends' names: one place for the model resources' types and the commands' choices."""

from __future__ import annotations

from typing import Literal, get_args

DetectorName = Literal["coco-ssd+yolov4-tiny", "coco-ssd", "yolov4-tiny", "grounding-dino", "owlv2", "oracle"]
SegmenterName = Literal["grabcut", "sam", "box"]

DETECTORS: tuple[str, ...] = get_args(DetectorName)
SEGMENTERS: tuple[str, ...] = get_args(SegmenterName)
DEFAULT_DETECTOR: DetectorName = "coco-ssd+yolov4-tiny"  # offline: the weights ship in packages
DEFAULT_SEGMENTER: SegmenterName = "grabcut"
PROMPTED_DETECTORS: tuple[str, ...] = ("grounding-dino", "owlv2")  # open vocabulary: prompted, local weights
WEIGHTED_SEGMENTERS: tuple[str, ...] = ("sam",)  # need a weights folder
