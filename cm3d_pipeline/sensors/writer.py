"""Writes one scene as a cm3d MCAP log (foxglove protobuf schemas), atomically.

The log is written to a hidden temporary file beside the target and renamed into place only
when `close()` succeeds, so a failed import never leaves a half-written log behind.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from types import TracebackType
from typing import Sequence

import foxglove
import numpy as np
import pyarrow as pa
from foxglove import channels as fc
from foxglove import messages as fm
from foxglove.mcap import MCAPCompression, MCAPWriteOptions
from numpy.typing import NDArray

from cm3d_pipeline.atomic import remove_stale_partials, temporary_path
from cm3d_pipeline.errors import Cm3dError
from cm3d_pipeline.geometry import matrix_to_quat, yaw_to_quat
from cm3d_pipeline.sensors import topics
from cm3d_pipeline.sensors.records import CameraInfo, Lane

_F32 = fm.PackedElementFieldNumericType.Float32
# Two sensors stamped at the same time must give the same ego pose within these (millimetres,
# micro-radians): real calibrations are rigid to float precision (~1e-7), never exactly.
POSE_TOLERANCE_M = 1e-3
POSE_TOLERANCE_RAD = 1e-5
# Chunks of 512 KiB: a read decompresses every chunk its time window touches, so smaller chunks
# make a keyframe's poses or ground truth alone cheap (bench_sensor_logs at nuScenes size: poses
# 7.5 -> 2.4 ms, ground truth 8.8 -> 2.2 ms, the whole keyframe 9.3 -> 5.6 ms against 4 MiB
# chunks) at the same file size (JPEG and points dominate it, not chunk overhead).
CHUNK_SIZE_BYTES = 1 << 19


def _stamp(timestamp_ns: int) -> fm.Timestamp:
    return fm.Timestamp(int(timestamp_ns) // 1_000_000_000, int(timestamp_ns) % 1_000_000_000)


def _transform_msg(timestamp_ns: int, parent: str, child: str, T: NDArray) -> fm.FrameTransform:
    q = matrix_to_quat(np.asarray(T)[:3, :3])
    t = np.asarray(T, dtype=np.float64)[:3, 3]
    return fm.FrameTransform(
        timestamp=_stamp(timestamp_ns),
        parent_frame_id=parent,
        child_frame_id=child,
        translation=fm.Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
        rotation=fm.Quaternion(w=float(q[0]), x=float(q[1]), y=float(q[2]), z=float(q[3])),
    )


def pose_msg(center: NDArray, yaw_rad: float) -> fm.Pose:
    """Foxglove pose of a box centre with a yaw about +z."""
    q = yaw_to_quat(float(yaw_rad))
    return fm.Pose(
        position=fm.Vector3(x=float(center[0]), y=float(center[1]), z=float(center[2])),
        orientation=fm.Quaternion(w=float(q[0]), x=float(q[1]), y=float(q[2]), z=float(q[3])),
    )


class SceneLogWriter:
    """Streams one scene into a cm3d MCAP log.

    Call order: construct (static calibration), `write_map` (optional), then per time step
    `write_sweep` / `write_camera` / `write_annotations` in roughly increasing time, then
    `add_keyframe` for each keyframe, then `close()`. Use as a context manager: an exception
    inside the block discards the temporary file.

    Args:
        path: the target .mcap file; its directory is created.
        scene_name: unique scene name (the Dagster partition key).
        dataset: where the data came from ("nuscenes", "av2", "synthetic", ...).
        cameras: calibration of every camera; images are optional per camera and keyframe.
        T_ego_from_lidar: (4, 4) LiDAR extrinsics.
        overwrite: replace an existing log at `path`.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        scene_name: str,
        dataset: str,
        cameras: Sequence[CameraInfo],
        T_ego_from_lidar: NDArray,
        description: str = "",
        overwrite: bool = False,
        chunk_size: int = CHUNK_SIZE_BYTES,
    ) -> None:
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise Cm3dError(f"{self.path}: a sensor log already exists (pass overwrite to replace it)")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_partials(self.path)  # a killed earlier import's leftovers
        self._tmp = temporary_path(self.path)
        self.scene_name = scene_name
        self.dataset = dataset
        self.description = description
        self.cameras = {c.name: c for c in cameras}
        self.T_ego_from_lidar = np.asarray(T_ego_from_lidar, dtype=np.float64)
        self._ctx = foxglove.Context()
        self._writer = foxglove.open_mcap(
            self._tmp,
            context=self._ctx,
            writer_options=MCAPWriteOptions(compression=MCAPCompression.Zstd, chunk_size=chunk_size),
        )
        self._channels: dict[str, object] = {}
        self._static_written = False
        self._poses: dict[int, NDArray] = {}
        self._pose_sensors: dict[int, str] = {}  # which sensor's pose was logged at each time
        self._start_ns: int | None = None
        self._sweep_times: list[int] = []
        self._camera_times: dict[str, set[int]] = {name: set() for name in self.cameras}
        self._annotation_times: set[int] = set()
        self._keyframes: list[dict] = []
        self._has_map = False
        self._has_instances = False
        self._closed = False

    # -- channels -----------------------------------------------------------------------------
    def _channel(self, topic: str, kind: type) -> object:
        if topic not in self._channels:
            self._channels[topic] = kind(topic, context=self._ctx)
        return self._channels[topic]

    def _log(self, topic: str, kind: type, msg: object, timestamp_ns: int) -> None:
        self._channel(topic, kind).log(msg, log_time=int(timestamp_ns))  # type: ignore[attr-defined]

    def _ensure_static(self, timestamp_ns: int) -> None:
        """Write ego->sensor extrinsics once, at the scene's first timestamp."""
        if self._static_written:
            return
        self._static_written = True
        self._start_ns = int(timestamp_ns)
        tf = fc.FrameTransformChannel
        self._log(topics.TF, tf, _transform_msg(timestamp_ns, topics.EGO_FRAME, topics.LIDAR_NAME,
                                                self.T_ego_from_lidar), timestamp_ns)
        for cam in self.cameras.values():
            self._log(topics.TF, tf, _transform_msg(timestamp_ns, topics.EGO_FRAME, cam.name,
                                                    cam.T_ego_from_camera), timestamp_ns)
            self._write_calibration(cam.name, timestamp_ns)

    def _write_calibration(self, camera: str, timestamp_ns: int) -> None:
        cam = self.cameras[camera]
        K = np.asarray(cam.K, dtype=np.float64)
        P = np.concatenate([K, np.zeros((3, 1))], axis=1)
        info = fm.CameraCalibration(
            timestamp=_stamp(timestamp_ns), frame_id=camera, width=cam.width, height=cam.height,
            distortion_model=cam.distortion_model, D=list(cam.D), K=K.reshape(-1).tolist(),
            R=np.eye(3).reshape(-1).tolist(), P=P.reshape(-1).tolist(),
        )
        self._log(topics.camera_info_topic(camera), fc.CameraCalibrationChannel, info, timestamp_ns)

    def _write_pose(self, timestamp_ns: int, T_global_from_ego: NDArray, sensor: str) -> None:
        """Log the ego pose at a sensor's timestamp once; another sensor at the same time must agree
        within POSE_TOLERANCE_M / POSE_TOLERANCE_RAD (what real calibration files meet: their
        ego->sensor chains are rigid to float precision, not exactly)."""
        T = np.asarray(T_global_from_ego, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise Cm3dError(f"scene {self.scene_name}: ego pose at {timestamp_ns} ns ({sensor}) is not a finite 4x4")
        if timestamp_ns in self._poses:
            first, by = self._poses[timestamp_ns], self._pose_sensors[timestamp_ns]
            shift = float(np.linalg.norm(first[:3, 3] - T[:3, 3]))
            cos = (np.trace(first[:3, :3].T @ T[:3, :3]) - 1.0) / 2.0
            turn = float(np.arccos(np.clip(cos, -1.0, 1.0)))
            if shift > POSE_TOLERANCE_M or turn > POSE_TOLERANCE_RAD:
                raise Cm3dError(f"scene {self.scene_name}: the ego poses of {by} and {sensor} at {timestamp_ns} ns differ by "
                                f"{shift * 1000:.3f} mm and {turn * 1e6:.1f} micro-rad (tolerance {POSE_TOLERANCE_M * 1000:g} mm, "
                                f"{POSE_TOLERANCE_RAD * 1e6:g} micro-rad): check the calibration or timestamps")
            return
        self._poses[timestamp_ns] = T
        self._pose_sensors[timestamp_ns] = sensor
        self._log(topics.TF, fc.FrameTransformChannel,
                  _transform_msg(timestamp_ns, topics.MAP_FRAME, topics.EGO_FRAME, T), timestamp_ns)

    # -- public API ---------------------------------------------------------------------------
    def write_map(self, lanes: Sequence[Lane], timestamp_ns: int) -> None:
        """Write lane centrelines (global frame, ordered along travel) as one SceneUpdate.

        The map is static: it is logged at the scene's first timestamp (where the reader looks
        for it) even when called after other messages; `timestamp_ns` is used when it is first.
        """
        self._ensure_static(timestamp_ns)
        timestamp_ns = self._start_ns if self._start_ns is not None else timestamp_ns
        entities = []
        for lane in lanes:
            pts = np.asarray(lane.points_xyz, dtype=np.float64)
            if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 2:
                raise Cm3dError(f"scene {self.scene_name}: lane {lane.lane_id} needs (M>=2, 3) points")
            colour = fm.Color(r=0.9, g=0.9, b=0.2, a=1.0) if lane.kind == "lane" else fm.Color(r=0.2, g=0.8, b=0.9, a=1.0)
            entities.append(
                fm.SceneEntity(
                    timestamp=_stamp(timestamp_ns),
                    frame_id=topics.MAP_FRAME,
                    id=str(lane.lane_id),
                    metadata=[fm.KeyValuePair(key="kind", value=lane.kind)],
                    lines=[
                        fm.LinePrimitive(
                            type=fm.LinePrimitiveLineType.LineStrip,
                            thickness=0.1,
                            points=[fm.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in pts],
                            color=colour,
                        )
                    ],
                )
            )
        self._log(topics.LANES, fc.SceneUpdateChannel, fm.SceneUpdate(entities=entities), timestamp_ns)
        self._has_map = True

    def write_sweep(
        self,
        timestamp_ns: int,
        points: NDArray,
        T_global_from_ego: NDArray,
        ring: NDArray | None = None,
    ) -> None:
        """Write one LiDAR sweep (N, 4: x, y, z, intensity in the LiDAR frame) and its ego pose."""
        timestamp_ns = int(timestamp_ns)
        self._ensure_static(timestamp_ns)
        pts = np.asarray(points, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] != 4:
            raise Cm3dError(f"scene {self.scene_name}: sweep at {timestamp_ns} ns must be (N, 4), got {pts.shape}")
        names = ["x", "y", "z", "intensity"]
        if ring is not None:
            pts = np.concatenate([pts, np.asarray(ring, dtype=np.float32).reshape(-1, 1)], axis=1)
            names.append("ring")
        fields = [fm.PackedElementField(name=n, offset=4 * i, type=_F32) for i, n in enumerate(names)]
        self._write_pose(timestamp_ns, T_global_from_ego, topics.LIDAR_NAME)
        msg = fm.PointCloud(
            timestamp=_stamp(timestamp_ns),
            frame_id=topics.LIDAR_NAME,
            pose=fm.Pose(position=fm.Vector3(), orientation=fm.Quaternion(w=1.0)),
            point_stride=4 * len(names),
            fields=fields,
            data=np.ascontiguousarray(pts).tobytes(),
        )
        self._log(topics.LIDAR, fc.PointCloudChannel, msg, timestamp_ns)
        self._sweep_times.append(timestamp_ns)

    def write_camera(
        self,
        camera: str,
        timestamp_ns: int,
        T_global_from_ego: NDArray,
        image: bytes | None = None,
        image_format: str = "jpeg",
        instances_png: bytes | None = None,
    ) -> None:
        """Write a camera's image at `timestamp_ns` with its calibration and the ego pose then.

        Calibration is also written once per camera at the scene start (static), so a camera
        without images still has one.

        Args:
            image: compressed image bytes, or None when only instance ids are written.
            instances_png: 16-bit PNG of per-pixel instance ids (0 = background), synthetic logs.
        """
        if camera not in self.cameras:
            raise Cm3dError(f"scene {self.scene_name}: camera {camera} was not declared")
        timestamp_ns = int(timestamp_ns)
        self._ensure_static(timestamp_ns)
        self._write_pose(timestamp_ns, T_global_from_ego, camera)
        if image is not None:
            self._write_calibration(camera, timestamp_ns)
            if image_format not in ("jpeg", "png"):
                raise Cm3dError(f"scene {self.scene_name}: camera {camera}: unsupported image format {image_format!r}")
            msg = fm.CompressedImage(timestamp=_stamp(timestamp_ns), frame_id=camera, data=bytes(image), format=image_format)
            self._log(topics.image_topic(camera), fc.CompressedImageChannel, msg, timestamp_ns)
        if instances_png is not None:
            msg = fm.CompressedImage(timestamp=_stamp(timestamp_ns), frame_id=camera, data=bytes(instances_png), format="png")
            self._log(topics.instances_topic(camera), fc.CompressedImageChannel, msg, timestamp_ns)
            self._has_instances = True
        self._camera_times[camera].add(timestamp_ns)

    def write_annotations(self, timestamp_ns: int, boxes: pa.Table) -> None:
        """Write ground-truth boxes (BOX_SCHEMA rows, global frame) for one keyframe."""
        timestamp_ns = int(timestamp_ns)
        self._ensure_static(timestamp_ns)
        cols = boxes.to_pydict()
        entities = []
        for i in range(boxes.num_rows):
            meta = {
                "class": cols["class"][i], "track_id": cols["track_id"][i],
                "num_lidar_pts": str(cols["num_points"][i]), "vx": repr(cols["vx"][i]),
                "vy": repr(cols["vy"][i]), "attribute": cols["attribute"][i],
            }
            entities.append(
                fm.SceneEntity(
                    timestamp=_stamp(timestamp_ns),
                    frame_id=topics.MAP_FRAME,
                    id=str(cols["track_id"][i] or i),
                    metadata=[fm.KeyValuePair(key=k, value=str(v)) for k, v in meta.items()],
                    cubes=[
                        fm.CubePrimitive(
                            pose=pose_msg((cols["x"][i], cols["y"][i], cols["z"][i]), cols["yaw"][i]),
                            size=fm.Vector3(x=cols["length"][i], y=cols["width"][i], z=cols["height"][i]),
                            color=fm.Color(r=0.1, g=0.9, b=0.1, a=0.3),
                        )
                    ],
                )
            )
        self._log(topics.ANNOTATIONS, fc.SceneUpdateChannel, fm.SceneUpdate(entities=entities), timestamp_ns)
        self._annotation_times.add(timestamp_ns)

    def add_keyframe(self, token: str, lidar_timestamp_ns: int, camera_timestamps_ns: dict[str, int | None]) -> None:
        """Declare a keyframe: its LiDAR sweep time and each camera's image time (None: no image)."""
        unknown = set(camera_timestamps_ns) - set(self.cameras)
        if unknown:
            raise Cm3dError(f"scene {self.scene_name}: keyframe {token} names undeclared cameras {sorted(unknown)}")
        self._keyframes.append(
            {"token": str(token), "lidar": int(lidar_timestamp_ns),
             "cameras": {c: (None if t is None else int(t)) for c, t in camera_timestamps_ns.items()}}
        )

    def _check_complete(self) -> None:
        sweeps = set(self._sweep_times)
        for kf in self._keyframes:
            if kf["lidar"] not in sweeps:
                raise Cm3dError(f"scene {self.scene_name}: keyframe {kf['token']} has no LiDAR sweep at {kf['lidar']} ns")
            for cam, t in kf["cameras"].items():
                if t is not None and t not in self._camera_times[cam]:
                    raise Cm3dError(f"scene {self.scene_name}: keyframe {kf['token']}: no {cam} data at {t} ns")
        if not self._keyframes:
            raise Cm3dError(f"scene {self.scene_name}: no keyframes were added")

    def close(self) -> Path:
        """Validate, write the metadata records, finish the file and move it into place."""
        if self._closed:
            return self.path
        self._check_complete()
        self._keyframes.sort(key=lambda kf: kf["lidar"])
        for kf in self._keyframes:  # the ego pose at each keyframe, so readers need no chunk for it
            T = self._poses[kf["lidar"]]
            kf["ego"] = [float(v) for v in T[:3, 3]] + [float(v) for v in matrix_to_quat(T[:3, :3])]
        self._writer.write_metadata(topics.SCENE_METADATA, {
            "name": self.scene_name,
            "dataset": self.dataset,
            "format_version": topics.FORMAT_VERSION,
            "cameras": json.dumps(list(self.cameras)),
            "lidar": topics.LIDAR_NAME,
            "has_annotations": json.dumps(bool(self._annotation_times)),
            "has_map": json.dumps(self._has_map),
            "has_instances": json.dumps(self._has_instances),
            "description": self.description,
        })
        self._writer.write_metadata(topics.KEYFRAMES_METADATA, {"keyframes": json.dumps(self._keyframes)})
        self._writer.write_metadata(topics.SWEEPS_METADATA, {"timestamps_ns": json.dumps(sorted(self._sweep_times))})
        self._writer.close()
        os.replace(self._tmp, self.path)
        self._closed = True
        return self.path

    def abort(self) -> None:
        """Discard the temporary file; the target path is left as it was."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.close()
        finally:
            self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> "SceneLogWriter":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        if exc_type is not None:
            self.abort()
            return
        try:
            self.close()
        except BaseException:
            self.abort()
            raise
