"""Running a trained detector: checkpoint to model, frames to boxes in the project's box schema.

Detections leave the model in the keyframe LiDAR frame and are converted once to the global
frame as BOX_SCHEMA rows (source "centerpoint", heading source "detector", attribute from
class and predicted speed as the importers assign it), so every exporter and `cm3d eval` take
predictions unchanged.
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
from cm3d_pipeline.training.checkpoint import checkpoint_config, file_sha256, read_checkpoint
from cm3d_pipeline.training.config import TrainingConfig
from cm3d_pipeline.training.decode import FrameDetections, decode_detections
from cm3d_pipeline.training.errors import CheckpointError
from cm3d_pipeline.training.frames import FrameReader, FrameRef, boxes_from_lidar
from cm3d_pipeline.training.model import CenterPoint, build_centerpoint

logger = logging.getLogger(__name__)

SOURCE = "centerpoint"


@dataclass
class Detector:
    """A trained model ready for inference.

    Attributes:
        model: the network, in eval mode, on `device`.
        config: its TrainingConfig.
        path, sha256: the checkpoint it came from.
        epoch: epochs it was trained for.
    """

    model: CenterPoint
    config: TrainingConfig
    path: Path
    sha256: str
    epoch: int
    device: torch.device


def load_detector(path: str | Path, device: str = "cpu") -> Detector:
    """Build the model a checkpoint describes and load its weights.

    Raises:
        CheckpointError: unreadable, or its weights do not fit the architecture it names.
    """
    path = Path(path)
    doc = read_checkpoint(path)
    config = checkpoint_config(doc, path)
    model = build_centerpoint(config, seed=0)
    try:
        model.load_state_dict(doc["model"])
    except RuntimeError as exc:
        raise CheckpointError(path, f"weights do not fit the model its config describes ({str(exc).splitlines()[0]})") from exc
    dev = torch.device(device)
    model.to(dev).eval()
    return Detector(model, config, path, file_sha256(path), int(doc["epoch"]), dev)


@torch.no_grad()
def detect(detector: Detector, points: Sequence[np.ndarray]) -> list[FrameDetections]:
    """Detections (LiDAR frame) for a batch of frames' (N, 5) points."""
    pts = [torch.from_numpy(np.ascontiguousarray(p, dtype=np.float32)) for p in points]
    flat = torch.cat(pts).to(detector.device) if pts else torch.zeros(0, 5, device=detector.device)
    index = torch.cat([torch.full((len(p),), i, dtype=torch.int64) for i, p in enumerate(pts)]).to(detector.device)
    output = detector.model(flat, index, len(pts))
    return decode_detections(output, detector.config)


def detections_table(det: FrameDetections, ref: FrameRef, timestamp_ns: int, T_global_from_lidar: np.ndarray,
                     classes: Sequence[str]) -> pa.Table:
    """One frame's detections as BOX_SCHEMA rows in the global frame."""
    if len(det) == 0:
        return empty_boxes()
    g = boxes_from_lidar(det.boxes, T_global_from_lidar)
    names = [classes[i] for i in det.labels]
    return boxes_table({
        "scene": ref.scene, "frame": ref.frame, "timestamp": timestamp_ns, "class": names, "score": det.scores,
        "x": g[:, 0], "y": g[:, 1], "z": g[:, 2], "length": g[:, 3], "width": g[:, 4], "height": g[:, 5],
        "yaw": g[:, 6], "vx": g[:, 7], "vy": g[:, 8], "source": SOURCE, "heading_source": "detector",
        "attribute": attributes_from_motion(names, np.hypot(g[:, 7], g[:, 8])),
    })


def predict_frames(detector: Detector, reader: FrameReader, frames: Iterable[FrameRef], *, batch_size: int = 1) -> dict[FrameRef, pa.Table]:
    """Detections of every frame (BOX_SCHEMA, global frame), with a progress line every 30 s."""
    frames = list(frames)
    out: dict[FrameRef, pa.Table] = {}
    started = last = time.perf_counter()
    for start in range(0, len(frames), batch_size):
        chunk = frames[start:start + batch_size]
        dets = detect(detector, [reader.points(ref) for ref in chunk])
        for ref, det in zip(chunk, dets):
            sample = reader.sample(ref)
            out[ref] = detections_table(det, ref, sample.timestamp_ns, reader.pose(ref), detector.config.classes)
        if time.perf_counter() - last > 30:
            last = time.perf_counter()
            logger.info("predicted %d of %d frames (%.0f ms per frame)", len(out), len(frames),
                        1000 * (last - started) / len(out))
    return out

