"""Running a trained detector: checkpoint to model, frames to boxes in the project's box schema.

Detections leave the model in the keyframe LiDAR frame and are converted once to the global
frame as BOX_SCHEMA rows (source: the model kind, "centerpoint", "bevfusion" or "bevfusion-c";
heading source "detector", attribute from class and predicted speed as the importers assign
it), so every exporter and `cm3d eval` take predictions unchanged. `load_detector` builds the
kind the checkpoint names; the camera models get each frame's test-time camera inputs (fit
width, bottom crop, no augmentation) from the same logs as the points.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import pyarrow as pa
import torch

from cm3d_pipeline.boxes import boxes_table, empty_boxes
from cm3d_pipeline.importers._common import attributes_from_motion
from cm3d_pipeline.training.camera_config import CAMERA_MODELS, CameraConfig
from cm3d_pipeline.training.camera_data import CameraData, collate_cameras
from cm3d_pipeline.training.checkpoint import (
    checkpoint_camera_config, checkpoint_config, checkpoint_model_kind, file_sha256, read_checkpoint, require_model_kind,
)
from cm3d_pipeline.training.config import TrainingConfig
from cm3d_pipeline.training.decode import FrameDetections, decode_detections
from cm3d_pipeline.training.errors import CheckpointError
from cm3d_pipeline.training.frames import FrameReader, FrameRef, boxes_from_lidar
from cm3d_pipeline.training.fusion import CameraInputs, Detector3D, build_model, forward_model

logger = logging.getLogger(__name__)

SOURCE = "centerpoint"  # the source column of CenterPoint's boxes; the camera models write their kind


@dataclass
class Detector:
    """A trained model ready for inference.

    Attributes:
        model: the network, in eval mode, on `device`.
        config: its TrainingConfig.
        path, sha256: the checkpoint it came from.
        epoch: epochs it was trained for.
        kind: "centerpoint", "bevfusion" or "bevfusion-c".
        camera_config: a camera model's CameraConfig; None for CenterPoint.
    """

    model: Detector3D
    config: TrainingConfig
    path: Path
    sha256: str
    epoch: int
    device: torch.device
    kind: str = "centerpoint"
    camera_config: CameraConfig | None = None

    @property
    def uses_camera(self) -> bool:
        return self.kind in CAMERA_MODELS

    @property
    def uses_lidar(self) -> bool:
        return self.kind != "bevfusion-c"


def load_detector(path: str | Path, device: str = "cpu", *, model: str | None = None) -> Detector:
    """Build the model a checkpoint describes (its kind, config and camera config) and load its weights.

    Args:
        model: the kind the caller expects; None takes whatever the checkpoint holds.

    Raises:
        CheckpointError: unreadable, of another kind than `model` (naming the file and both
            kinds), or its weights do not fit the architecture it names.
    """
    path = Path(path)
    doc = read_checkpoint(path)
    if model is not None:
        require_model_kind(doc, path, model)
    kind = checkpoint_model_kind(doc, path)
    config = checkpoint_config(doc, path)
    camera = checkpoint_camera_config(doc, path)
    net = build_model(kind, config, camera, seed=0)
    try:
        net.load_state_dict(doc["model"])
    except RuntimeError as exc:
        raise CheckpointError(path, f"weights do not fit the {kind} model its config describes "
                                    f"({str(exc).splitlines()[0]})") from exc
    dev = torch.device(device)
    net.to(dev).eval()
    return Detector(net, config, path, file_sha256(path), int(doc["epoch"]), dev, kind, camera)


@torch.no_grad()
def detect(detector: Detector, points: Sequence[np.ndarray], camera: CameraInputs | None = None) -> list[FrameDetections]:
    """Detections (LiDAR frame) for a batch of frames' (N, 5) points and, for a camera model, their camera inputs."""
    pts = [torch.from_numpy(np.ascontiguousarray(p, dtype=np.float32)) for p in points]
    flat = torch.cat(pts).to(detector.device) if pts else torch.zeros(0, 5, device=detector.device)
    index = torch.cat([torch.full((len(p),), i, dtype=torch.int64) for i, p in enumerate(pts)]).to(detector.device)
    output = forward_model(detector.model, detector.kind, flat, index, len(pts),
                           camera.to(detector.device) if camera is not None else None)
    return decode_detections(output, detector.config)


def detections_table(det: FrameDetections, ref: FrameRef, timestamp_ns: int, T_global_from_lidar: np.ndarray,
                     classes: Sequence[str], source: str = SOURCE) -> pa.Table:
    """One frame's detections as BOX_SCHEMA rows in the global frame (`source`: the model that found them)."""
    if len(det) == 0:
        return empty_boxes()
    g = boxes_from_lidar(det.boxes, T_global_from_lidar)
    names = [classes[i] for i in det.labels]
    return boxes_table({
        "scene": ref.scene, "frame": ref.frame, "timestamp": timestamp_ns, "class": names, "score": det.scores,
        "x": g[:, 0], "y": g[:, 1], "z": g[:, 2], "length": g[:, 3], "width": g[:, 4], "height": g[:, 5],
        "yaw": g[:, 6], "vx": g[:, 7], "vy": g[:, 8], "source": source, "heading_source": "detector",
        "attribute": attributes_from_motion(names, np.hypot(g[:, 7], g[:, 8])),
    })


def predict_frames(detector: Detector, reader: FrameReader, frames: Iterable[FrameRef], *, batch_size: int = 1) -> dict[FrameRef, pa.Table]:
    """Detections of every frame (BOX_SCHEMA, global frame), with a progress line every 30 s.

    A camera model gets each frame's test-time camera inputs from the reader's logs (no
    augmentation; bev_aug the identity); a camera-only model reads no points.
    """
    frames = list(frames)
    out: dict[FrameRef, pa.Table] = {}
    cameras = CameraData(reader, detector.camera_config) if detector.camera_config is not None else None
    started = last = time.perf_counter()
    for start in range(0, len(frames), batch_size):
        chunk = frames[start:start + batch_size]
        points = [reader.points(ref) if detector.uses_lidar else np.zeros((0, 5), np.float32) for ref in chunk]
        camera = collate_cameras([cameras.frame(ref) for ref in chunk]) if cameras is not None else None
        dets = detect(detector, points, camera)
        source = SOURCE if detector.kind == "centerpoint" else detector.kind
        for ref, det in zip(chunk, dets):
            sample = reader.sample(ref)
            out[ref] = detections_table(det, ref, sample.timestamp_ns, reader.pose(ref), detector.config.classes, source)
        if time.perf_counter() - last > 30:
            last = time.perf_counter()
            logger.info("predicted %d of %d frames (%.0f ms per frame)", len(out), len(frames),
                        1000 * (last - started) / len(out))
    return out

