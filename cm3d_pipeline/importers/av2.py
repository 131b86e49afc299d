"""Importer for Argoverse 2 sensor-dataset logs: one cm3d log per log directory.

A log directory (`<split>/<log_id>/`) holds `sensors/lidar/<ts>.feather` (x, y, z float16 in
the egovehicle frame, intensity uint8, laser_number, offset_ns), `city_SE3_egovehicle.feather`,
and optionally `calibration/egovehicle_SE3_sensor.feather` and `intrinsics.feather`,
`sensors/cameras/<camera>/<ts>.jpg`, `annotations.feather` and `map/log_map_archive_*.json`.

- AV2 sweeps are already in the egovehicle frame (both LiDARs merged), so the log's
  T_ego_from_lidar is the identity; `laser_number` becomes the ring and `offset_ns` is dropped.
- Cameras are named CAM_<AV2 NAME> (e.g. CAM_RING_FRONT_CENTER); every calibrated camera is
  declared, images are optional per camera: a keyframe gets, per camera, the image nearest in
  time within `max_image_offset_ms`, with the ego pose at the image's own time.
- A log without `calibration/`, or without any image, is imported LiDAR-only with one warning:
  its keyframes get the class-agnostic LiDAR-only boxes as labels (docs/importers.md).
- Keyframes: every annotated sweep (every `keyframe_every`-th); all sweeps are kept. A log
  without annotations.feather gets every (subsampled) sweep as an unannotated keyframe.
- Boxes, classes, velocities, attributes: see `_av2_annotations`; lanes: `_av2_map`.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from cm3d_pipeline.errors import DatasetError
from cm3d_pipeline.geometry import make_transform
from cm3d_pipeline.importers import _av2_annotations, _av2_map
from cm3d_pipeline.importers._av2_annotations import read_feather
from cm3d_pipeline.importers._common import (
    ImageSource, ImportResult, KeyframeSource, ScenePlan, SweepSource, check_outputs, check_plausible_points, write_scene,
)
from cm3d_pipeline.importers._poses import PoseTable
from cm3d_pipeline.sensors.records import CameraInfo

logger = logging.getLogger(__name__)

DATASET = "av2"
POSES_FILE = "city_SE3_egovehicle.feather"


def import_av2(src: str | Path, out_dir: str | Path, *, keyframe_every: int = 1, max_image_offset_ms: float = 100.0,
               overwrite: bool = False) -> list[ImportResult]:
    """Import one AV2 log directory, or every log under a split (or dataset) directory.

    Args:
        src: a log directory, or a folder whose children (or grandchildren) are log directories.
        out_dir: where OUT/<log_id>.mcap is written.
        keyframe_every: keep every n-th annotated sweep as a keyframe (1: all).
        max_image_offset_ms: an image further than this from a keyframe's sweep is not used.
        overwrite: replace existing logs.

    Raises:
        DatasetError: no log found, or a log's files are missing or malformed.
    """
    if keyframe_every < 1:
        raise ValueError(f"keyframe_every must be >= 1, got {keyframe_every}")
    logs = find_logs(Path(src))
    out_dir = Path(out_dir)
    check_outputs(out_dir, [log.name for log in logs], overwrite)
    results = []
    for i, log_dir in enumerate(logs):
        logger.info("AV2 log %d/%d: %s", i + 1, len(logs), log_dir.name)
        plan = plan_log(log_dir, keyframe_every=keyframe_every, max_image_offset_ns=int(max_image_offset_ms * 1e6))
        results.append(write_scene(plan, out_dir, read_sweep, overwrite=overwrite))
    return results


def find_logs(src: Path) -> list[Path]:
    """Log directories at `src`, among its children, or among its grandchildren (sorted)."""
    if not src.is_dir():
        raise DatasetError(src, "no such folder (expected an Argoverse 2 log or split directory)")
    if _is_log(src):
        return [src]
    children = sorted(p for p in src.iterdir() if p.is_dir())
    logs = [p for p in children if _is_log(p)]
    if not logs:
        logs = [g for p in children for g in sorted(p.iterdir()) if g.is_dir() and _is_log(g)]
    if not logs:
        raise DatasetError(src, f"no Argoverse 2 log directories found (a log has sensors/lidar/ and {POSES_FILE})")
    return logs


def _is_log(path: Path) -> bool:
    return (path / "sensors" / "lidar").is_dir() or (path / POSES_FILE).is_file()


SWEEP_COLUMNS = ("x", "y", "z", "intensity", "laser_number")


def read_sweep(path: Path) -> tuple[NDArray, NDArray]:
    """An AV2 sweep feather -> points (N, 4) float32 x, y, z, intensity (ego frame), ring (N,).

    Columns are read by the names and types the file's schema declares (any order, any numeric
    type: AV2 writes float16 x, y, z and uint8 intensity); the points read back must be plausible.
    """
    table = read_feather(path, SWEEP_COLUMNS)
    schema = table.schema
    wrong = [f"{c} ({schema.field(c).type})" for c in SWEEP_COLUMNS
             if not (pa.types.is_floating(schema.field(c).type) or pa.types.is_integer(schema.field(c).type))]
    if wrong:
        raise DatasetError(path, f"columns {', '.join(wrong)} are not numeric (an Argoverse 2 sweep holds numbers)")
    points = np.stack([table.column(c).to_numpy().astype(np.float32) for c in ("x", "y", "z", "intensity")], 1)
    check_plausible_points(points, path, "the columns hold other quantities than AV2's x, y, z (m) and intensity")
    return points, table.column("laser_number").to_numpy().astype(np.float32)


# -- planning -------------------------------------------------------------------------------------
def plan_log(log_dir: Path, *, keyframe_every: int = 1, max_image_offset_ns: int = 100_000_000) -> ScenePlan:
    """The plan of one log (see module docstring); reads poses, calibration, annotations, map."""
    poses = read_poses(log_dir / POSES_FILE)
    calib_dir = log_dir / "calibration"
    cameras = read_cameras(calib_dir) if calib_dir.is_dir() else {}
    sweep_files = _timestamped_files(log_dir / "sensors" / "lidar", ".feather")
    if not sweep_files:
        raise DatasetError(log_dir / "sensors" / "lidar", "no LiDAR sweeps (<timestamp_ns>.feather)")
    sweeps = [SweepSource(t, path, poses.at(t)) for t, path in sweep_files]
    ann_path = log_dir / "annotations.feather"
    annotations = _av2_annotations.read_annotations(ann_path) if ann_path.is_file() else None
    kf_times = _keyframe_times(log_dir, [t for t, _ in sweep_files], annotations)[::keyframe_every]
    boxes, dropped = ({}, None) if annotations is None else _av2_annotations.keyframe_boxes(
        annotations, poses, kf_times, log_dir.name, ann_path)
    images, camera_times = _images(log_dir, cameras, kf_times, poses, max_image_offset_ns)
    if not images:
        why = "no calibration/ folder" if not cameras else "no camera image near any keyframe under sensors/cameras/"
        logger.warning("AV2 log %s: %s; importing it LiDAR-only (its keyframes get class-agnostic LiDAR-only labels)",
                       log_dir.name, why)
    keyframes = [KeyframeSource(token=f"{log_dir.name}:{t}", lidar_timestamp_ns=t, camera_timestamps_ns=camera_times[t],
                                boxes=boxes.get(t)) for t in kf_times]
    map_file = _av2_map.find_map_file(log_dir)
    lanes = _av2_map.read_lanes(map_file) if map_file is not None else []
    plan = ScenePlan(name=log_dir.name, dataset=DATASET, cameras=list(cameras.values()), T_ego_from_lidar=np.eye(4),
                     sweeps=sweeps, images=images, keyframes=keyframes, lanes=lanes,
                     description=f"Argoverse 2 log {log_dir} (keyframe_every={keyframe_every})")
    if dropped:
        plan.dropped.update(dropped)
    return plan


def _keyframe_times(log_dir: Path, sweep_times: list[int], annotations: dict[str, NDArray] | None) -> list[int]:
    """Sweep times that are annotated (all sweep times for a log without annotations)."""
    if annotations is None:
        logger.info("%s: no annotations.feather; every sweep is an unannotated keyframe candidate", log_dir.name)
        return sweep_times
    annotated = set(int(t) for t in np.unique(annotations["timestamp_ns"]))
    times = [t for t in sweep_times if t in annotated]
    if len(annotated) > len(times):
        logger.info("%s: %d annotated timestamps have no LiDAR sweep file; skipped", log_dir.name, len(annotated) - len(times))
    if not times:
        raise DatasetError(log_dir / "annotations.feather", "no annotated timestamp has a LiDAR sweep file")
    return times


def read_poses(path: Path) -> PoseTable:
    """city_SE3_egovehicle.feather as a PoseTable (T_global_from_ego; global = city frame)."""
    cols = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
    table = read_feather(path, cols)
    c = {name: table.column(name).to_numpy() for name in cols}
    return PoseTable(c["timestamp_ns"], np.stack([c["qw"], c["qx"], c["qy"], c["qz"]], 1),
                     np.stack([c["tx_m"], c["ty_m"], c["tz_m"]], 1), source=path)


def read_cameras(calib_dir: Path) -> dict[str, CameraInfo]:
    """Calibration of every camera in intrinsics.feather, keyed by AV2 camera name."""
    intr = read_feather(calib_dir / "intrinsics.feather",
                         ("sensor_name", "fx_px", "fy_px", "cx_px", "cy_px", "k1", "k2", "k3", "height_px", "width_px"))
    extr = read_feather(calib_dir / "egovehicle_SE3_sensor.feather",
                         ("sensor_name", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m"))
    extrinsics = {row["sensor_name"]: row for row in extr.to_pylist()}
    cameras = {}
    for row in intr.to_pylist():
        name = row["sensor_name"]
        if name not in extrinsics:
            raise DatasetError(calib_dir / "egovehicle_SE3_sensor.feather", f"no extrinsics for camera {name}")
        e = extrinsics[name]
        K = np.array([[row["fx_px"], 0.0, row["cx_px"]], [0.0, row["fy_px"], row["cy_px"]], [0.0, 0.0, 1.0]])
        cameras[name] = CameraInfo(
            name=camera_name(name), width=int(row["width_px"]), height=int(row["height_px"]), K=K,
            T_ego_from_camera=make_transform([e["qw"], e["qx"], e["qy"], e["qz"]], [e["tx_m"], e["ty_m"], e["tz_m"]]),
            # AV2's radial model (k1, k2, k3) in plumb_bob order (k1, k2, p1, p2, k3).
            distortion_model="plumb_bob", D=(float(row["k1"]), float(row["k2"]), 0.0, 0.0, float(row["k3"])),
        )
    return cameras


def camera_name(av2_name: str) -> str:
    """The cm3d camera name of an AV2 camera: ring_front_center -> CAM_RING_FRONT_CENTER."""
    return "CAM_" + av2_name.upper()


def _timestamped_files(folder: Path, suffix: str) -> list[tuple[int, Path]]:
    """(timestamp_ns, path) of files named <timestamp_ns><suffix> in a folder, sorted by time."""
    if not folder.is_dir():
        return []
    out = []
    for path in folder.iterdir():
        if path.name.endswith(suffix) and path.name[: -len(suffix)].isdigit():
            out.append((int(path.name[: -len(suffix)]), path))
    return sorted(out)


def _images(log_dir: Path, cameras: dict[str, CameraInfo], kf_times: list[int], poses: PoseTable,
            max_offset_ns: int) -> tuple[list[ImageSource], dict[int, dict[str, int | None]]]:
    """The image of each camera nearest each keyframe (within max_offset_ns), and the keyframes'
    camera timestamps."""
    camera_times: dict[int, dict[str, int | None]] = {t: {} for t in kf_times}
    images: dict[tuple[str, int], ImageSource] = {}
    for av2_name, cam in cameras.items():
        files = _timestamped_files(log_dir / "sensors" / "cameras" / av2_name, ".jpg")
        stamps = np.array([t for t, _ in files], dtype=np.int64)
        for t in kf_times:
            camera_times[t][cam.name] = None
            if not len(stamps):
                continue
            j = int(np.argmin(np.abs(stamps - t)))
            if abs(int(stamps[j]) - t) > max_offset_ns:
                continue
            t_img = int(stamps[j])
            camera_times[t][cam.name] = t_img
            images.setdefault((cam.name, t_img), ImageSource(cam.name, t_img, files[j][1], poses.at(t_img)))
    return sorted(images.values(), key=lambda im: (im.timestamp_ns, im.camera)), camera_times
