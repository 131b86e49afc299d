"""Run a detector over keyframes of a scene log: camera views in batches, one table per frame."""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence

import pyarrow as pa

from cm3d_pipeline.errors import Cm3dError
from cm3d_pipeline.labeling.detectors.base import CameraView, DetectorBackend, detections_table
from cm3d_pipeline.labeling.detectors.errors import FRAME_DATA_ERRORS, CameraCalibrationError
from cm3d_pipeline.sensors.reader import SceneLog
from cm3d_pipeline.sensors.records import Keyframe

logger = logging.getLogger(__name__)


def camera_views(log: SceneLog, index: int, cameras: Sequence[str] | None = None, *, decode: bool = True,
                 instances: bool = True) -> list[CameraView]:
    """Camera views of keyframe `index` (cameras with an image, in log order).

    Args:
        cameras: restrict to these cameras; None = all cameras with an image at the keyframe.
        decode: decode the images; False leaves `CameraView.image` None and checks only the
            size in each image's header (for backends whose `needs_pixels` is False).
        instances: decode the synthetic logs' instance images (`CameraView.instance_ids`) and
            read the ground-truth annotations (`CameraView.annotations`, else None), which only
            the oracle reads.

    Raises:
        CameraCalibrationError: a camera has an image but no calibration.
        SensorLogError: an image cannot be decoded or does not match its calibration.
    """
    return keyframe_views(log, log.keyframe(index, annotations=instances), cameras, decode=decode, instances=instances)


def keyframe_views(log: SceneLog, frame: Keyframe, cameras: Sequence[str] | None = None, *,
                   decode: bool = True, instances: bool = True) -> list[CameraView]:
    """Camera views of a keyframe read from `log` (see camera_views)."""
    index = frame.index
    views = []
    for cam, image in frame.images.items():
        if cameras is not None and cam not in cameras:
            continue
        info = frame.cameras.get(cam)
        if info is None:
            raise CameraCalibrationError(frame.scene, index, cam, sorted(frame.cameras))
        ids = log.decode_instances(frame, cam) if instances and cam in frame.instances else None
        if decode:
            pixels = log.decode_image(image)
        else:
            log.image_size(image)  # the header's size, checked against the calibration
            pixels = None
        views.append(CameraView(scene=frame.scene, frame=index, camera=cam, image=pixels, info=info,
                                T_global_from_ego=frame.T_global_from_ego_at_camera[cam],
                                annotations=frame.annotations, instance_ids=ids))
    return views


def iter_view_batches(log: SceneLog, indices: Sequence[int], batch_size: int, *, decode: bool = True,
                      instances: bool = True, damaged: dict[int, Cm3dError] | None = None) -> Iterator[list[CameraView]]:
    """Views of the given keyframes, all cameras, in batches of at most `batch_size` images.

    With a `damaged` dict, a keyframe whose images or calibration cannot be read is recorded
    there (index -> error) and left out; without one the error is raised.
    """
    batch: list[CameraView] = []
    for index in indices:
        try:
            views = camera_views(log, index, decode=decode, instances=instances)
        except FRAME_DATA_ERRORS as exc:
            if damaged is None:
                raise
            damaged[index] = exc
            continue
        for view in views:
            batch.append(view)
            if len(batch) >= batch_size:
                yield batch
                batch = []
    if batch:
        yield batch


def detect_keyframes(log: SceneLog, indices: Sequence[int], detector: DetectorBackend, *, batch_size: int = 6,
                     damaged: dict[int, Cm3dError] | None = None) -> dict[int, pa.Table]:
    """Detections (DETECTION_SCHEMA) of every camera of the given keyframes, one table per keyframe.

    Frames whose cameras find nothing get an empty table. With a `damaged` dict, keyframes whose
    images cannot be read are recorded there and get no table (iter_view_batches).
    """
    tables: dict[int, list[pa.Table]] = {i: [] for i in indices}
    for batch in iter_view_batches(log, indices, batch_size, decode=detector.needs_pixels, instances=detector.is_oracle,
                                   damaged=damaged):
        found = detector.detect(batch)
        for view, dets in zip(batch, found):
            tables[view.frame].append(detections_table([view], [dets], detector.name))
    logger.info("%s: %d keyframes of %s", detector.name, len(indices), log.name)
    return {i: pa.concat_tables(t) if t else detections_table([], [], detector.name) for i, t in tables.items()
            if damaged is None or i not in damaged}
