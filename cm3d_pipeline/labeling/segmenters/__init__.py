"""Box-prompted segmenters behind one interface (base.SegmenterBackend): sam, grabcut, box; plus mask erosion."""

from cm3d_pipeline.labeling.segmenters.base import SegmenterBackend, box_masks, erode_masks, masks_table
from cm3d_pipeline.labeling.segmenters.box import BoxSegmenter
from cm3d_pipeline.labeling.segmenters.frames import segment_frame_detections, segment_keyframes
from cm3d_pipeline.labeling.segmenters.grabcut import GrabCutSegmenter

__all__ = [
    "BoxSegmenter", "GrabCutSegmenter", "SegmenterBackend", "box_masks", "erode_masks", "masks_table",
    "segment_frame_detections", "segment_keyframes",
]
