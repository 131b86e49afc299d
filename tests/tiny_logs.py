"""Tiny, fully controlled sensor logs for unit tests (a few hundred points, small images)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
from mcap.reader import make_reader
from mcap.writer import Writer

from cm3d_pipeline.boxes import boxes_table
from cm3d_pipeline.geometry import make_transform, yaw_to_quat
from cm3d_pipeline.sensors import CameraInfo, Lane, SceneLogWriter
from cm3d_pipeline.synth.config import SynthConfig

SWEEP_PERIOD_NS = 50_000_000
START_NS = 1_600_000_000_000_000_000


def keyframes_only(config: SynthConfig) -> SynthConfig:
    """The synthetic world as an extract without sweep files comes: its only sweeps are its 2 Hz keyframes."""
    return dataclasses.replace(config, timing=dataclasses.replace(config.timing, sweeps_per_keyframe=1, sweep_rate_hz=2.0,
                                                                  extra_sweeps=0))


def tiny_camera(name: str = "CAM_FRONT", yaw: float = 0.0) -> CameraInfo:
    """A 160x90 camera 1.5 m up, looking along ego +x rotated by `yaw`."""
    R_ego_from_cam = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=float)
    Rz = make_transform(yaw_to_quat(yaw), np.zeros(3))[:3, :3]
    K = np.array([[100.0, 0, 80], [0, 100.0, 45], [0, 0, 1]])
    return CameraInfo(name, 160, 90, K, make_transform(Rz @ R_ego_from_cam, [1.0, 0.0, 1.5]))


def write_tiny_log(
    path: Path,
    *,
    scene: str = "tiny-0000",
    num_keyframes: int = 2,
    sweeps_per_keyframe: int = 2,
    cameras: tuple[str, ...] = ("CAM_FRONT",),
    image_bytes: bytes | None = None,
    nan_at_sweep: int | None = None,
    seed: int = 0,
    chunk_size: int = 4 << 20,
    overwrite: bool = False,
) -> Path:
    """Write a small valid log: ego moving +1 m per sweep along x, one car box, one lane."""
    rng = np.random.default_rng(seed)
    cams = [tiny_camera(c, yaw=i * np.pi / 3) for i, c in enumerate(cameras)]
    img = image_bytes if image_bytes is not None else cv2.imencode(".jpg", rng.integers(0, 255, (90, 160, 3), dtype=np.uint8))[1].tobytes()
    with SceneLogWriter(path, scene_name=scene, dataset="tiny", cameras=cams, T_ego_from_lidar=make_transform(np.eye(3), [0, 0, 1.8]),
                        chunk_size=chunk_size, overwrite=overwrite) as w:
        w.write_map([Lane("lane-0", "lane", np.array([[-10.0, 0, 0], [100.0, 0, 0]])),
                     Lane("conn-0", "lane_connector", np.array([[100.0, 0, 0], [110.0, 5, 0]]))], START_NS)
        n_sweeps = num_keyframes * sweeps_per_keyframe
        for s in range(n_sweeps):
            t = START_NS + s * SWEEP_PERIOD_NS
            pose = make_transform(np.eye(3), [float(s), 0.0, 0.0])
            pts = rng.uniform(-20, 20, (300, 4)).astype(np.float32)
            pts[:, 3] = rng.uniform(0, 1, 300)
            if nan_at_sweep == s:
                pts[7, 1] = np.nan
            w.write_sweep(t, pts, pose, ring=np.arange(300) % 32)
            if s % sweeps_per_keyframe == 0:
                cam_times = {}
                for c in cameras:
                    tc = t + 3_000_000
                    w.write_camera(c, tc, pose, img)
                    cam_times[c] = tc
                w.write_annotations(t, boxes_table({
                    "x": [10.0 + s], "y": [2.0], "z": [0.8], "length": [4.5], "width": [1.8], "height": [1.5],
                    "yaw": [0.1], "class": ["car"], "track_id": ["car-1"], "num_points": [12], "attribute": ["vehicle.moving"],
                    "vx": [2.0], "vy": [0.0],
                }))
                w.add_keyframe(f"{scene}-kf{s // sweeps_per_keyframe}", t, cam_times)
    return path


def copy_log_without(src: Path, dst: Path, *, topic: str | None = None, metadata: str | None = None) -> Path:
    """Copy an MCAP log record by record, dropping one topic's channel and messages or one metadata record."""
    with open(src, "rb") as f_in, open(dst, "wb") as f_out:
        reader = make_reader(f_in)
        summary = reader.get_summary()
        writer = Writer(f_out)
        writer.start()
        schema_ids, channel_ids = {}, {}
        for ch in summary.channels.values():
            if ch.topic == topic:
                continue
            sc = summary.schemas[ch.schema_id]
            if sc.id not in schema_ids:
                schema_ids[sc.id] = writer.register_schema(sc.name, sc.encoding, sc.data)
            channel_ids[ch.id] = writer.register_channel(ch.topic, ch.message_encoding, schema_ids[sc.id], dict(ch.metadata))
        for _schema, ch, msg in reader.iter_messages(log_time_order=False):
            if ch.id in channel_ids:
                writer.add_message(channel_ids[ch.id], msg.log_time, msg.data, msg.publish_time)
        for rec in reader.iter_metadata():
            if rec.name != metadata:
                writer.add_metadata(rec.name, dict(rec.metadata))
        writer.finish()
    return dst
