"""2D detector backends behind one interface (base.DetectorBackend): coco-ssd, grounding-dino, owlv2, oracle.

Importing this package is cheap; transformers loads only when a transformers backend is built.
"""

from cm3d_pipeline.labeling.detectors.base import CameraView, Detections, DetectorBackend, detections_table
from cm3d_pipeline.labeling.detectors.errors import BackendConfigError, CameraCalibrationError, ModelWeightsError
from cm3d_pipeline.labeling.detectors.frames import camera_views, detect_keyframes
from cm3d_pipeline.labeling.detectors.nms import box_iou, classwise_nms, nms

__all__ = [
    "BackendConfigError", "CameraCalibrationError", "CameraView", "Detections", "DetectorBackend", "ModelWeightsError",
    "box_iou", "camera_views", "classwise_nms", "detect_keyframes", "detections_table", "nms",
]
