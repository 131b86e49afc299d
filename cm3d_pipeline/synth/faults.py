"""Damaged copies of valid sensor logs, for fault-injection tests and the soak (bench/soak_faults.py).

Each function writes `dst` from a whole log `src` with one fault of a kind real drives show:
a truncated or bit-flipped file, a topic missing, NaN points, an undecodable JPEG, an empty
file, a half-copied (growing) file. `strip_cameras` is no fault: it makes the LiDAR-only copy
of a log (no camera topics, no camera in the metadata), as a log without cameras is written.
Record-level edits copy the MCAP record by record (raw message bytes, as `cm3d export` does).
"""

from __future__ import annotations

import json
import shutil
import struct
from collections.abc import Callable
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from cm3d_pipeline.sensors import topics
from cm3d_pipeline.sensors.reader import DecoderFactory
from cm3d_pipeline.sensors.writer import CHUNK_SIZE_BYTES

FAULT_KINDS: tuple[str, ...] = ("truncated", "bit_flip", "dropped_topic", "nan_points", "corrupt_jpeg", "zero_byte",
                                "growing", "bad_name")
"""Every kind `inject` makes."""

MessageEdit = Callable[[str, int, bytes, object], bytes]
"""(topic, log time ns, raw message bytes, decoded message) -> the bytes to write."""


def rewrite_log(src: Path, dst: Path, *, drop: Callable[[str], bool] = lambda topic: False,
                edit: MessageEdit | None = None, metadata: Callable[[str, dict], dict] | None = None) -> Path:
    """Copy `src` to `dst` record by record, leaving out the channels whose topic `drop` accepts,
    passing every message through `edit` and every metadata record through `metadata`."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    with open(src, "rb") as f_in, open(dst, "wb") as f_out:
        reader = make_reader(f_in, decoder_factories=[DecoderFactory()])
        header, summary = reader.get_header(), reader.get_summary()
        writer = Writer(f_out, chunk_size=CHUNK_SIZE_BYTES, compression=CompressionType.ZSTD)
        writer.start(profile=header.profile, library=header.library)
        schema_ids = {0: 0}
        for schema in summary.schemas.values():
            schema_ids[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
        channel_ids = {ch.id: writer.register_channel(ch.topic, ch.message_encoding, schema_ids[ch.schema_id], dict(ch.metadata))
                       for ch in summary.channels.values() if not drop(ch.topic)}
        for _schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            if channel.id not in channel_ids:
                continue
            data = edit(channel.topic, message.log_time, message.data, decoded) if edit else message.data
            writer.add_message(channel_ids[channel.id], message.log_time, data, message.publish_time, message.sequence)
        for record in reader.iter_metadata():
            values = dict(record.metadata)
            writer.add_metadata(record.name, metadata(record.name, values) if metadata else values)
        writer.finish()
    return dst


def strip_cameras(src: Path, dst: Path) -> Path:
    """The LiDAR-only copy of a log: no image, calibration or instance topic, no camera declared."""
    def is_camera_topic(topic: str) -> bool:
        return topic.endswith(("/image", "/camera_info", "/instances"))

    def without_cameras(name: str, values: dict) -> dict:
        if name == topics.SCENE_METADATA:
            return {**values, "cameras": "[]", "has_instances": "false"}
        if name == topics.KEYFRAMES_METADATA:
            return {**values, "keyframes": json.dumps([{**kf, "cameras": {}} for kf in json.loads(values["keyframes"])])}
        return values

    return rewrite_log(src, dst, drop=is_camera_topic, metadata=without_cameras)


def drop_topic(src: Path, dst: Path, topic: str = topics.LIDAR) -> Path:
    """A copy without one required topic (metadata unchanged, so the log contradicts itself)."""
    return rewrite_log(src, dst, drop=lambda t: t == topic)


def nan_points(src: Path, dst: Path, *, sweep: int | None = None, keyframe: int = 0, num_points: int = 3) -> Path:
    """A copy whose `sweep`-th LiDAR sweep (default: keyframe `keyframe`'s own sweep) has
    `num_points` x coordinates set to NaN."""
    from cm3d_pipeline.sensors.reader import SceneLog

    count = {"n": -1}
    with SceneLog(src) as log:
        keyframe_time = log.info.keyframes[keyframe].lidar_timestamp_ns

    def edit(topic: str, t: int, raw: bytes, msg: object) -> bytes:
        if topic != topics.LIDAR:
            return raw
        count["n"] += 1
        if count["n"] != sweep if sweep is not None else t != keyframe_time:
            return raw
        data = bytes(msg.data)  # the point buffer sits verbatim inside the serialized message
        start = raw.find(data)
        stride, x = int(msg.point_stride), {f.name: f.offset for f in msg.fields}["x"]
        out = bytearray(raw)
        for k in range(min(num_points, len(data) // stride)):
            out[start + k * stride + x: start + k * stride + x + 4] = struct.pack("<f", float("nan"))
        return bytes(out)

    return rewrite_log(src, dst, edit=edit)


def corrupt_jpeg(src: Path, dst: Path, *, image: int = 0) -> Path:
    """A copy whose `image`-th camera image has its JPEG start marker overwritten (undecodable)."""
    count = {"n": -1}

    def edit(topic: str, t: int, raw: bytes, msg: object) -> bytes:
        if not topic.endswith("/image"):
            return raw
        count["n"] += 1
        if count["n"] != image:
            return raw
        data = bytes(msg.data)
        start = raw.find(data)
        return raw[:start] + b"\x00" * 16 + raw[start + 16:]

    return rewrite_log(src, dst, edit=edit)


def truncate(src: Path, dst: Path, fraction: float = 0.6) -> Path:
    """The first `fraction` of the file's bytes (a copy cut short)."""
    data = src.read_bytes()
    dst.write_bytes(data[: int(len(data) * fraction)])
    return dst


def flip_bits(src: Path, dst: Path, *, seed: int = 0, num_bytes: int = 8) -> Path:
    """A copy with `num_bytes` bytes inverted inside one data chunk's compressed records (bit rot)."""
    with open(src, "rb") as f:
        summary = make_reader(f).get_summary()
    chunk = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[0]
    data = bytearray(src.read_bytes())
    lo = chunk.chunk_start_offset + chunk.chunk_length - chunk.compressed_size
    hi = chunk.chunk_start_offset + chunk.chunk_length
    for i in np.random.default_rng(seed).integers(lo, hi, num_bytes):
        data[int(i)] ^= 0xFF
    dst.write_bytes(bytes(data))
    return dst


def zero_byte(src: Path, dst: Path) -> Path:
    """An empty file under the log's name."""
    dst.write_bytes(b"")
    return dst


def growing(src: Path, dst: Path, fraction: float = 0.4) -> Path:
    """A copy still in progress: its first `fraction`; `finish_copy(src, dst)` completes it."""
    return truncate(src, dst, fraction)


def finish_copy(src: Path, dst: Path) -> Path:
    """Complete a `growing` copy."""
    shutil.copyfile(src, dst)
    return dst


def inject(kind: str, src: Path, dst: Path) -> Path:
    """Write `dst` from `src` with the fault `kind` (one of FAULT_KINDS); "bad_name" is the whole
    log under `dst`, whose name the caller makes invalid."""
    makers: dict[str, Callable[[Path, Path], Path]] = {
        "truncated": truncate, "bit_flip": flip_bits, "dropped_topic": drop_topic, "nan_points": nan_points,
        "corrupt_jpeg": corrupt_jpeg, "zero_byte": zero_byte, "growing": growing,
        "bad_name": lambda s, d: Path(shutil.copyfile(s, d)),
    }
    if kind not in makers:
        raise ValueError(f"unknown fault kind {kind!r}; expected one of {', '.join(FAULT_KINDS)}")
    return makers[kind](src, dst)
