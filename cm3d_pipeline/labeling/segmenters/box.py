"""The `box` segmenter: the mask is the box itself (an ablation of the segmentation step)."""

from __future__ import annotations

from numpy.typing import NDArray

from cm3d_pipeline.labeling.segmenters.base import SegmenterBackend, box_masks


class BoxSegmenter(SegmenterBackend):
    """Masks that fill their boxes."""

    name = "box"
    needs_pixels = False  # a box mask depends on the image size only

    def segment(self, image: NDArray, boxes: NDArray) -> NDArray:
        return box_masks(boxes, image.shape[0], image.shape[1])
