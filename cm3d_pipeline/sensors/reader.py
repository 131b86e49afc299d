"""Reads and validates cm3d MCAP sensor logs, with random access by keyframe through the index.

Opening a log reads only the footer, the summary, the metadata records and the first chunk
(static calibration, extrinsics, lanes). A keyframe read decompresses only the chunks that
overlap that keyframe's time window.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any, Iterable, Iterator

import cv2
import numpy as np
import pyarrow as pa
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from numpy.typing import NDArray

from cm3d_pipeline.boxes import boxes_table
from cm3d_pipeline.errors import IncompleteLogError, SensorLogError
from cm3d_pipeline.geometry import make_transform, quat_to_yaw
from cm3d_pipeline.sensors import topics
from cm3d_pipeline.sensors.image_header import image_size as compressed_image_size
from cm3d_pipeline.storage import as_path, open_for_reading
from cm3d_pipeline.sensors.records import (
    CameraImage,
    CameraInfo,
    Keyframe,
    KeyframeRef,
    Lane,
    LidarSweep,
    SceneInfo,
    SweepDirection,
)

logger = logging.getLogger(__name__)



def _ns(stamp: Any) -> int:
    return int(stamp.seconds) * 1_000_000_000 + int(stamp.nanos)


def _transform(msg: Any) -> NDArray:
    r, t = msg.rotation, msg.translation
    return make_transform(np.array([r.w, r.x, r.y, r.z]), np.array([t.x, t.y, t.z]))


class SceneLog:
    """One scene's MCAP log, opened for random access.

    Args:
        path: the .mcap file: a local path or an fsspec URL (read by range requests).

    Raises:
        SensorLogError: the file is missing, truncated, corrupt, or lacks a required topic,
            metadata record or calibration; the message names the file, topic and timestamp.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = as_path(path)
        if not self.path.is_file():
            raise SensorLogError(self.path, "no such sensor log")
        self._file = None
        try:
            self._file = open_for_reading(self.path)  # one open: a remote log's blocks are fetched once
            self._check_magic()
            self._read_summary()
            self._check_topics()
            self._read_static()
        except BaseException as exc:
            if self._file is not None:
                self._file.close()
            if isinstance(exc, OSError):  # permissions, I/O errors, an object store refusing the read
                raise SensorLogError(self.path, f"cannot be read ({type(exc).__name__}: {exc.strerror or exc})") from exc
            raise

    # -- opening and validation ---------------------------------------------------------------
    def _check_magic(self) -> None:
        f = self._file
        size = f.seek(0, os.SEEK_END)
        n = len(topics.MCAP_MAGIC)
        f.seek(0)
        head = f.read(n)
        if size < 2 * n:
            raise IncompleteLogError(self.path, f"file is {size} bytes, too short to be an MCAP log")
        f.seek(size - n)
        tail = f.read(n)
        if head != topics.MCAP_MAGIC:
            raise SensorLogError(self.path, "not an MCAP file (bad magic bytes at the start)")
        if tail != topics.MCAP_MAGIC:
            raise IncompleteLogError(self.path, "MCAP file is truncated (no end magic); re-import or re-copy it")

    def _read_summary(self) -> None:
        self._file.seek(0)
        try:
            self._reader = make_reader(self._file, validate_crcs=True, decoder_factories=[DecoderFactory()])
            self._summary = self._reader.get_summary()
            metadata = {rec.name: dict(rec.metadata) for rec in self._reader.iter_metadata()}
        except Exception as exc:  # the mcap library raises several unrelated types here
            raise SensorLogError(self.path, f"cannot read the MCAP summary ({type(exc).__name__}: {exc})") from exc
        if self._summary is None or self._summary.statistics is None:
            raise IncompleteLogError(self.path, "the MCAP file has no summary section (truncated or not closed)")
        self.topics = {ch.topic: ch for ch in self._summary.channels.values()}
        self.info = self._parse_metadata(metadata)

    def _parse_metadata(self, metadata: dict[str, dict[str, str]]) -> SceneInfo:
        for name in (topics.SCENE_METADATA, topics.KEYFRAMES_METADATA, topics.SWEEPS_METADATA):
            if name not in metadata:
                raise SensorLogError(self.path, f"metadata record {name!r} is missing")
        scene = metadata[topics.SCENE_METADATA]
        try:
            cameras = tuple(json.loads(scene["cameras"]))
            keyframes = tuple(
                KeyframeRef(index=i, token=kf["token"], lidar_timestamp_ns=int(kf["lidar"]),
                            camera_timestamps_ns={c: (None if t is None else int(t)) for c, t in kf["cameras"].items()},
                            ego_pose=tuple(float(v) for v in kf["ego"]) if kf.get("ego") is not None else None)
                for i, kf in enumerate(json.loads(metadata[topics.KEYFRAMES_METADATA]["keyframes"]))
            )
            sweeps = tuple(int(t) for t in json.loads(metadata[topics.SWEEPS_METADATA]["timestamps_ns"]))
            info = SceneInfo(
                name=scene["name"], dataset=scene["dataset"], cameras=cameras, keyframes=keyframes,
                sweep_timestamps_ns=sweeps, has_annotations=json.loads(scene["has_annotations"]),
                has_map=json.loads(scene["has_map"]), has_instances=json.loads(scene.get("has_instances", "false")),
                format_version=scene["format_version"], description=scene.get("description", ""),
            )
        except (KeyError, ValueError, TypeError) as exc:
            raise SensorLogError(self.path, f"malformed scene metadata ({type(exc).__name__}: {exc})") from exc
        if info.format_version != topics.FORMAT_VERSION:
            raise SensorLogError(self.path, f"format version {info.format_version} is not supported (expected {topics.FORMAT_VERSION})")
        if not keyframes:
            raise SensorLogError(self.path, "the log lists no keyframes")
        return info

    def _check_topics(self) -> None:
        required = [topics.LIDAR, topics.TF] + [topics.camera_info_topic(c) for c in self.info.cameras]
        if self.info.has_map:
            required.append(topics.LANES)
        if self.info.has_annotations:
            required.append(topics.ANNOTATIONS)
        for cam in self.info.cameras:
            if any(kf.camera_timestamps_ns.get(cam) is not None for kf in self.info.keyframes):
                required.append(topics.image_topic(cam))
        for topic in required:
            if topic not in self.topics:
                raise SensorLogError(self.path, "required topic is missing", topic=topic)

    def _read_static(self) -> None:
        """Read extrinsics, calibration and lanes, all written at the scene's first timestamp."""
        start = int(self._summary.statistics.message_start_time)
        wanted = [topics.TF, topics.LANES] + [topics.camera_info_topic(c) for c in self.info.cameras]
        extrinsics: dict[str, NDArray] = {}
        calibration: dict[str, Any] = {}
        lanes: list[Lane] = []
        for topic, log_time, msg in self._messages(wanted, start, start + 1):
            if topic == topics.TF and msg.parent_frame_id == topics.EGO_FRAME:
                extrinsics.setdefault(msg.child_frame_id, _transform(msg))
            elif topic == topics.LANES:
                lanes.extend(self._parse_lanes(msg))
            elif topic.endswith("/camera_info"):
                calibration.setdefault(topic.split("/")[1], msg)
        if topics.LIDAR_NAME not in extrinsics:
            raise SensorLogError(self.path, "no static ego->LIDAR_TOP transform at the scene start", topic=topics.TF, timestamp_ns=start)
        self.T_ego_from_lidar = extrinsics[topics.LIDAR_NAME]
        self.cameras: dict[str, CameraInfo] = {}
        for cam in self.info.cameras:
            if cam not in calibration:
                raise SensorLogError(self.path, "no calibration at the scene start", topic=topics.camera_info_topic(cam), timestamp_ns=start)
            if cam not in extrinsics:
                raise SensorLogError(self.path, f"no static ego->{cam} transform at the scene start", topic=topics.TF, timestamp_ns=start)
            msg = calibration[cam]
            K = np.asarray(msg.K, dtype=np.float64)
            if K.shape != (9,) or not np.all(np.isfinite(K)) or msg.width <= 0 or msg.height <= 0:
                raise SensorLogError(self.path, "calibration has no valid K or image size", topic=topics.camera_info_topic(cam), timestamp_ns=start)
            self.cameras[cam] = CameraInfo(name=cam, width=int(msg.width), height=int(msg.height), K=K.reshape(3, 3),
                                           T_ego_from_camera=extrinsics[cam], distortion_model=msg.distortion_model, D=tuple(msg.D))
        if self.info.has_map and not lanes:
            raise SensorLogError(self.path, "the metadata says the log has a map but no lanes are at the scene start", topic=topics.LANES, timestamp_ns=start)
        self._lanes = lanes

    def _parse_lanes(self, msg: Any) -> list[Lane]:
        lanes = []
        for entity in msg.entities:
            kind = next((kv.value for kv in entity.metadata if kv.key == "kind"), "lane")
            for line in entity.lines:
                pts = np.array([[p.x, p.y, p.z] for p in line.points], dtype=np.float64)
                if len(pts) >= 2:
                    lanes.append(Lane(lane_id=entity.id, kind=kind, points_xyz=pts))
        return lanes

    def _messages(self, wanted: Iterable[str], start_ns: int, end_ns: int) -> Iterator[tuple[str, int, Any]]:
        """Decoded messages of the wanted topics with start_ns <= log_time < end_ns."""
        present = [t for t in wanted if t in self.topics]
        if not present:
            return
        it = self._reader.iter_decoded_messages(topics=present, starting_at=start_ns, ending_before=end_ns, log_time_order=False)
        while True:
            try:
                _schema, channel, message, decoded = next(it)
            except StopIteration:
                return
            except Exception as exc:  # chunk CRC, decompression, protobuf and record errors
                raise SensorLogError(
                    self.path, f"corrupt data while reading {', '.join(present)} in [{start_ns}, {end_ns}) ns "
                    f"({type(exc).__name__}: {exc})", timestamp_ns=start_ns) from exc
            yield channel.topic, int(message.log_time), decoded

    # -- public API ---------------------------------------------------------------------------
    @property
    def name(self) -> str:
        """The dataset's scene name, from the metadata (e.g. "scene-0061")."""
        return self.info.name

    @property
    def scene(self) -> str:
        """The scene key: the file stem, which is also the Dagster partition key and fills box tables' `scene`."""
        return self.path.stem

    @property
    def num_keyframes(self) -> int:
        return len(self.info.keyframes)

    @property
    def lanes(self) -> list[Lane]:
        """Lane and lane-connector centrelines, global frame (empty when the log has no map)."""
        return list(self._lanes)

    def keyframe(self, index: int, *, annotations: bool = True) -> Keyframe:
        """Read keyframe `index` (0-based): its sweep, images, poses and annotations (`annotations`
        False leaves them None: parsing them is a third of a keyframe read, and only ground-truth
        readers need them).

        Raises:
            SensorLogError: index out of range, or the keyframe's sweep, pose, image or calibration
                is missing or corrupt.
        """
        ref = self._keyframe_ref(index)
        times = {ref.lidar_timestamp_ns} | {t for t in ref.camera_timestamps_ns.values() if t is not None}
        cams = [c for c, t in ref.camera_timestamps_ns.items() if t is not None]
        wanted = [topics.LIDAR, topics.TF] + ([topics.ANNOTATIONS] if annotations else [])
        for cam in cams:
            wanted += [topics.image_topic(cam), topics.camera_info_topic(cam), topics.instances_topic(cam)]
        poses: dict[int, NDArray] = {}
        found: dict[tuple[str, int], Any] = {}
        for topic, t, msg in self._messages(wanted, min(times), max(times) + 1):
            if t not in times:
                continue
            if topic == topics.TF:
                if msg.parent_frame_id == topics.MAP_FRAME and msg.child_frame_id == topics.EGO_FRAME:
                    poses[t] = _transform(msg)
            else:
                found[(topic, t)] = msg
        sweep_msg = found.get((topics.LIDAR, ref.lidar_timestamp_ns))
        if sweep_msg is None:
            raise SensorLogError(self.path, f"keyframe {index} has no LiDAR sweep", topic=topics.LIDAR, timestamp_ns=ref.lidar_timestamp_ns)
        points, ring = self._decode_points(sweep_msg, ref.lidar_timestamp_ns)
        sweep = LidarSweep(ref.lidar_timestamp_ns, points, T_global_from_ego=self._pose(poses, ref.lidar_timestamp_ns), ring=ring)
        frame = Keyframe(scene=self.scene, ref=ref, sweep=sweep, T_ego_from_lidar=self.T_ego_from_lidar, cameras=dict(self.cameras))
        for cam in cams:
            t = ref.camera_timestamps_ns[cam]
            if (topics.camera_info_topic(cam), t) not in found:
                raise SensorLogError(self.path, f"keyframe {index} has an image but no calibration", topic=topics.camera_info_topic(cam), timestamp_ns=t)
            image = found.get((topics.image_topic(cam), t))
            if image is None:
                raise SensorLogError(self.path, f"keyframe {index} has no image", topic=topics.image_topic(cam), timestamp_ns=t)
            frame.images[cam] = CameraImage(camera=cam, timestamp_ns=t, format=image.format, data=bytes(image.data))
            frame.T_global_from_ego_at_camera[cam] = self._pose(poses, t)
            inst = found.get((topics.instances_topic(cam), t))
            if inst is not None:
                frame.instances[cam] = bytes(inst.data)
        if annotations and self.info.has_annotations:
            msg = found.get((topics.ANNOTATIONS, ref.lidar_timestamp_ns))
            frame.annotations = self._parse_annotations(msg, index, ref.lidar_timestamp_ns)
        return frame

    def keyframe_poses(self, index: int) -> tuple[NDArray, dict[str, NDArray]]:
        """The ego poses of keyframe `index` alone: at its LiDAR time and at each of its images' times.

        Reads only the pose topic, for stages that need a keyframe's geometry but not its
        points or images (2.4 ms against 5.6 for `keyframe` at nuScenes size, bench_sensor_logs).

        Returns:
            (T_global_from_ego at the LiDAR timestamp, {camera: T_global_from_ego at its image time}).

        Raises:
            SensorLogError: index out of range, or a pose is missing.
        """
        ref = self._keyframe_ref(index)
        cams = {c: t for c, t in ref.camera_timestamps_ns.items() if t is not None}
        times = {ref.lidar_timestamp_ns, *cams.values()}
        poses: dict[int, NDArray] = {}
        for _, t, msg in self._messages([topics.TF], min(times), max(times) + 1):
            if t in times and msg.parent_frame_id == topics.MAP_FRAME and msg.child_frame_id == topics.EGO_FRAME:
                poses[t] = _transform(msg)
        return self._pose(poses, ref.lidar_timestamp_ns), {c: self._pose(poses, t) for c, t in cams.items()}

    def camera_image(self, index: int, camera: str) -> CameraImage:
        """One camera's compressed image of keyframe `index`, reading only its image topic (for
        overlays and previews; 1.8 ms against 6.2 for `keyframe` at nuScenes size).

        Raises:
            SensorLogError: index out of range, or the keyframe has no image from `camera`.
        """
        ref = self._keyframe_ref(index)
        t = ref.camera_timestamps_ns.get(camera)
        topic = topics.image_topic(camera)
        if t is None:
            raise SensorLogError(self.path, f"keyframe {index} has no image from {camera}", topic=topic)
        for _, stamp, msg in self._messages([topic], t, t + 1):
            if stamp == t:
                return CameraImage(camera=camera, timestamp_ns=t, format=msg.format, data=bytes(msg.data))
        raise SensorLogError(self.path, f"keyframe {index} has no image", topic=topic, timestamp_ns=t)

    def annotations(self, index: int) -> pa.Table | None:
        """The ground-truth boxes of keyframe `index` alone (BOX_SCHEMA, global frame), as `keyframe` gives them.

        Reads only the annotation topic at the keyframe's LiDAR time, for stages that need the
        ground truth but not the points or images. None when the log carries no ground truth.

        Raises:
            SensorLogError: index out of range, or the keyframe's ground-truth message is missing or corrupt.
        """
        t = self._keyframe_ref(index).lidar_timestamp_ns
        if not self.info.has_annotations:
            return None
        msg = next((m for _, time, m in self._messages([topics.ANNOTATIONS], t, t + 1) if time == t), None)
        return self._parse_annotations(msg, index, t)

    def sweep_times(self, index: int, num_sweeps: int, direction: SweepDirection = "past",
                    max_lag_s: float | None = None) -> list[int]:
        """Timestamps (ns) of the sweeps `sweeps` reads: the keyframe's, then up to num_sweeps - 1
        neighbours (past or future) nearest first, none more than max_lag_s from the keyframe (None: any)."""
        if num_sweeps < 1:
            raise ValueError(f"num_sweeps must be >= 1, got {num_sweeps}")
        t0 = self._keyframe_ref(index).lidar_timestamp_ns
        all_times = sorted(self.info.sweep_timestamps_ns)
        if direction == "past":
            chosen = [t for t in all_times if t <= t0][::-1][:num_sweeps]
        elif direction == "future":
            chosen = [t for t in all_times if t >= t0][:num_sweeps]
        else:
            raise ValueError(f"direction must be 'past' or 'future', got {direction!r}")
        if max_lag_s is not None:
            chosen = [t for t in chosen if abs(t - t0) <= max_lag_s * 1e9]
        return chosen

    def sweeps(self, index: int, num_sweeps: int, direction: SweepDirection = "past",
               max_lag_s: float | None = None) -> list[LidarSweep]:
        """The keyframe's sweep plus up to num_sweeps - 1 neighbours (past or future), nearest first,
        none more than max_lag_s from the keyframe (None: any).

        A neighbour sweep that is missing or damaged is left out with a warning (it costs only
        itself); a damaged keyframe sweep raises SensorLogError.

        Each sweep stays in the LiDAR frame with the ego pose at its own timestamp, so callers
        can move it into the keyframe's frame exactly (METHOD.md, LiDAR accumulation).
        """
        chosen = self.sweep_times(index, num_sweeps, direction, max_lag_s)
        t0 = self._keyframe_ref(index).lidar_timestamp_ns
        wanted_times = set(chosen)
        msgs: dict[int, Any] = {}
        poses: dict[int, NDArray] = {}
        for topic, t, msg in self._messages([topics.LIDAR, topics.TF], min(chosen), max(chosen) + 1):
            if t not in wanted_times:
                continue
            if topic == topics.LIDAR:
                msgs[t] = msg
            elif msg.parent_frame_id == topics.MAP_FRAME and msg.child_frame_id == topics.EGO_FRAME:
                poses[t] = _transform(msg)
        out = []
        for t in chosen:
            try:
                if t not in msgs:
                    raise SensorLogError(self.path, "sweep listed in the metadata is missing", topic=topics.LIDAR, timestamp_ns=t)
                points, ring = self._decode_points(msgs[t], t)
                out.append(LidarSweep(t, points, T_global_from_ego=self._pose(poses, t), ring=ring))
            except SensorLogError as exc:  # a damaged neighbour costs only itself; the keyframe's own sweep is required
                if t == t0:
                    raise
                logger.warning("keyframe %d: leaving out a damaged sweep: %s", index, exc)
        return out

    def decode_image(self, image: CameraImage) -> NDArray:
        """Decode a compressed image to (H, W, 3) uint8 BGR, checking it against the calibration."""
        buf = np.frombuffer(image.data, dtype=np.uint8)
        decoded = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
        if decoded is None:
            raise SensorLogError(self.path, f"image ({image.format}, {buf.size} bytes) cannot be decoded",
                                 topic=topics.image_topic(image.camera), timestamp_ns=image.timestamp_ns)
        self._check_image_size(image, (decoded.shape[1], decoded.shape[0]))
        return decoded

    def image_size(self, image: CameraImage) -> tuple[int, int]:
        """(width, height) of a compressed image from its header (no decode), checked against the calibration.

        Raises:
            SensorLogError: the header cannot be read, or its size differs from the calibration's.
        """
        size = compressed_image_size(image.data)
        if size is None:
            raise SensorLogError(self.path, f"image ({image.format}, {len(image.data)} bytes) cannot be decoded: no readable JPEG/PNG header",
                                 topic=topics.image_topic(image.camera), timestamp_ns=image.timestamp_ns)
        self._check_image_size(image, size)
        return size

    def _check_image_size(self, image: CameraImage, size: tuple[int, int]) -> None:
        """Raise when an image's (width, height) differs from its camera's calibration."""
        cam = self.cameras[image.camera]
        if size != (cam.width, cam.height):
            raise SensorLogError(self.path, f"image is {size[0]}x{size[1]} but the calibration says {cam.width}x{cam.height}",
                                 topic=topics.image_topic(image.camera), timestamp_ns=image.timestamp_ns)

    def decode_instances(self, frame: Keyframe, camera: str) -> NDArray:
        """Per-pixel instance ids (H, W) uint16 of a synthetic keyframe's camera (0 = background)."""
        topic = topics.instances_topic(camera)
        t = frame.ref.camera_timestamps_ns.get(camera)
        if camera not in frame.instances:
            raise SensorLogError(self.path, f"keyframe {frame.index} has no instance image", topic=topic, timestamp_ns=t)
        ids = cv2.imdecode(np.frombuffer(frame.instances[camera], np.uint8), cv2.IMREAD_UNCHANGED)
        if ids is None or ids.ndim != 2:
            raise SensorLogError(self.path, "instance image cannot be decoded as a 16-bit PNG", topic=topic, timestamp_ns=t)
        return ids.astype(np.uint16, copy=False)

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> "SceneLog":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- decoding helpers ---------------------------------------------------------------------
    def _keyframe_ref(self, index: int) -> KeyframeRef:
        """The index entry of keyframe `index`; a SensorLogError naming the file when it does not exist."""
        if not 0 <= index < self.num_keyframes:
            raise SensorLogError(self.path, f"keyframe {index} does not exist (the scene has {self.num_keyframes})")
        return self.info.keyframes[index]

    def _pose(self, poses: dict[int, NDArray], t: int) -> NDArray:
        if t not in poses:
            raise SensorLogError(self.path, "no map->ego pose at this sensor timestamp", topic=topics.TF, timestamp_ns=t)
        return poses[t]

    def _decode_points(self, msg: Any, t: int) -> tuple[NDArray, NDArray | None]:
        offsets = {f.name: f.offset for f in msg.fields}
        missing = [n for n in ("x", "y", "z", "intensity") if n not in offsets]
        stride = int(msg.point_stride)
        data = bytes(msg.data)
        if missing or stride <= 0 or len(data) % stride:
            raise SensorLogError(self.path, f"malformed point cloud (missing fields {missing}, stride {stride}, {len(data)} bytes)",
                                 topic=topics.LIDAR, timestamp_ns=t)
        n = len(data) // stride
        floats = np.frombuffer(data, dtype="<f4") if stride % 4 == 0 and all(o % 4 == 0 for o in offsets.values()) else None
        if floats is not None:  # the common layout: 4-byte aligned float32 fields
            table = floats.reshape(n, stride // 4)
            points = table[:, [offsets[c] // 4 for c in ("x", "y", "z", "intensity")]].astype(np.float32)
            ring = table[:, offsets["ring"] // 4].astype(np.float32) if "ring" in offsets else None
        else:
            raw = np.frombuffer(data, dtype=np.uint8).reshape(n, stride)

            def column(name: str) -> NDArray:
                off = offsets[name]
                return raw[:, off:off + 4].copy().view("<f4").reshape(-1)

            points = np.stack([column(c) for c in ("x", "y", "z", "intensity")], axis=1).astype(np.float32)
            ring = column("ring").astype(np.float32) if "ring" in offsets else None
        bad = ~np.isfinite(points).all(axis=1)
        if bad.any():
            raise SensorLogError(self.path, f"{int(bad.sum())} of {len(points)} points are NaN or infinite (first at index {int(np.argmax(bad))})",
                                 topic=topics.LIDAR, timestamp_ns=t)
        return points, ring

    def _parse_annotations(self, msg: Any, index: int, t: int) -> pa.Table:
        if msg is None:
            raise SensorLogError(self.path, f"keyframe {index} has no ground-truth message", topic=topics.ANNOTATIONS, timestamp_ns=t)
        cols: dict[str, list] = {k: [] for k in ("x", "y", "z", "length", "width", "height", "yaw", "class", "track_id", "num_points", "vx", "vy", "attribute")}
        for entity in msg.entities:
            meta = {kv.key: kv.value for kv in entity.metadata}
            for cube in entity.cubes:
                p, q = cube.pose.position, cube.pose.orientation
                cols["x"].append(p.x); cols["y"].append(p.y); cols["z"].append(p.z)
                cols["length"].append(cube.size.x); cols["width"].append(cube.size.y); cols["height"].append(cube.size.z)
                cols["yaw"].append(quat_to_yaw([q.w, q.x, q.y, q.z]))
                cols["class"].append(meta.get("class", ""))
                cols["track_id"].append(meta.get("track_id", entity.id))
                cols["num_points"].append(int(meta.get("num_lidar_pts", -1)))
                cols["vx"].append(float(meta.get("vx", 0.0))); cols["vy"].append(float(meta.get("vy", 0.0)))
                cols["attribute"].append(meta.get("attribute", ""))
        n = len(cols["x"])
        return boxes_table({**cols, "scene": self.scene, "frame": index, "timestamp": t, "score": 1.0,
                            "source": "ground_truth", "heading_source": "ground_truth"} if n else
                           {**{k: np.zeros(0) for k in ("x", "y", "z", "length", "width", "height", "yaw")}})
