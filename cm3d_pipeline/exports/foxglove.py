"""A scene's sensor log plus its pseudo-labels as one Foxglove-viewable MCAP (docs/exports.md).

The output holds every record of the input log byte for byte (so `SceneLog` reads it as the
input) and one more channel, `/pseudo_labels` by default: a `foxglove.SceneUpdate` at each
keyframe's LiDAR time with one entity per box. An entity is a cube in frame `map` (pose = box
centre and yaw, size = (length, width, height)) coloured by class (`exports.palette`), a text
label "<class> <score>", and metadata `class`, `score`, `source`, `heading_source`,
`num_points`, `track_id`, `vx`, `vy`, `attribute`. Each update first deletes every entity of
the topic, so a keyframe shows only its own boxes; keyframes without boxes get an update with
the deletion only.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import pyarrow as pa
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.schema import build_file_descriptor_set

from cm3d_pipeline.atomic import atomic_write
from cm3d_pipeline.storage import as_path, is_remote, open_for_reading
from cm3d_pipeline.boxes import BOX_SCHEMA, boxes_table, empty_boxes
from cm3d_pipeline.errors import SensorLogError
from cm3d_pipeline.exports._boxes import check_boxes
from cm3d_pipeline.exports._mcap_copy import copy_with_channel
from cm3d_pipeline.exports.errors import ExportError
from cm3d_pipeline.exports.palette import class_colour
from cm3d_pipeline.geometry import quat_to_yaw
from cm3d_pipeline.sensors import topics
from cm3d_pipeline.sensors.reader import SceneLog

PSEUDO_LABELS_TOPIC = "/pseudo_labels"
BOX_ALPHA = 0.5
TEXT_FONT_SIZE_M = 0.6


def export_foxglove(log_path: str | Path, boxes: pa.Table, out_path: str | Path, *, topic: str = PSEUDO_LABELS_TOPIC) -> Path:
    """Write the scene log at `log_path` plus `boxes` as SceneUpdates on `topic` to `out_path`.

    The file is written to a hidden temporary file beside `out_path`, opened with `SceneLog`
    to check it, and renamed into place; on any error no file is left and an existing
    `out_path` is kept. An existing `out_path` is replaced on success.

    Args:
        log_path: The scene's cm3d sensor log (MCAP).
        boxes: BOX_SCHEMA rows of that scene (global frame); `frame` is the keyframe index,
            `scene` the log's file stem or scene name. Zero rows give a file whose updates are
            all empty.
        out_path: The .mcap file to write; its folder is created. Must not be `log_path`.
        topic: Topic of the pseudo-label channel; the input log must not have it already.

    Returns:
        `out_path`.

    Raises:
        SensorLogError: the input log is invalid, or a chunk of it is corrupt.
        ExportError: the boxes do not fit the log (unknown scene or frame, non-finite
            geometry, missing columns), the log already has `topic`, or `out_path` is the input.
    """
    log_path, out_path = as_path(log_path), as_path(out_path)
    remote = is_remote(out_path) or is_remote(log_path)
    if (str(out_path) == str(log_path)) if remote else out_path.resolve() == log_path.resolve():
        raise ExportError(out_path, "the export would overwrite its own input log; choose another folder")
    with SceneLog(log_path) as log:
        if topic in log.topics:
            raise ExportError(log_path, f"the log already has a {topic} topic; export from the original log")
        times = [kf.lidar_timestamp_ns for kf in log.info.keyframes]
        names = {log_path.stem, log.name}
    check_boxes(boxes, names, len(times), where=f"boxes for {log_path}")
    updates = scene_updates(boxes, times)
    messages = [(t, update.SerializeToString()) for t, update in updates]
    schema = build_file_descriptor_set(SceneUpdate).SerializeToString()
    def write(tmp: Path) -> None:
        _copy(log_path, tmp, topic, schema, messages)
        with SceneLog(tmp):  # the export must read back as a valid cm3d log
            pass

    return atomic_write(out_path, write)


def _copy(log_path: Path, tmp: Path, topic: str, schema: bytes, messages: list[tuple[int, bytes]]) -> None:
    """copy_with_channel, with the MCAP library's errors about the input reported as SensorLogError."""
    try:
        copy_with_channel(log_path, tmp, topic=topic, schema_name=SceneUpdate.DESCRIPTOR.full_name,
                          schema_data=schema, messages=messages)
    except OSError:
        raise
    except Exception as exc:  # chunk CRC, decompression and record errors have unrelated types
        raise SensorLogError(log_path, f"cannot copy the log's records ({type(exc).__name__}: {exc})") from exc


def scene_updates(boxes: pa.Table, keyframe_times_ns: Sequence[int]) -> list[tuple[int, SceneUpdate]]:
    """One (LiDAR time ns, SceneUpdate) per keyframe, in keyframe order, with that frame's boxes.

    Args:
        boxes: BOX_SCHEMA rows (global frame) whose `frame` indexes `keyframe_times_ns`.
        keyframe_times_ns: Each keyframe's LiDAR timestamp, ns.
    """
    cols = boxes.to_pydict()
    rows_of: dict[int, list[int]] = {i: [] for i in range(len(keyframe_times_ns))}
    for r, frame in enumerate(cols["frame"]):
        rows_of[int(frame)].append(r)
    out = []
    for frame, t in enumerate(keyframe_times_ns):
        update = SceneUpdate()
        deletion = update.deletions.add()
        deletion.timestamp.FromNanoseconds(int(t))
        deletion.type = SceneEntityDeletion.ALL
        rows = rows_of[frame]
        ids = _entity_ids([cols["track_id"][r] for r in rows])
        for r, entity_id in zip(rows, ids):
            _fill_entity(update.entities.add(), cols, r, int(t), entity_id)
        out.append((int(t), update))
    return out


def _entity_ids(track_ids: list[str]) -> list[str]:
    """Track ids where present and unique within the update, else "box-<i>"."""
    counts = Counter(track_ids)
    return [tid if tid and counts[tid] == 1 else f"box-{i}" for i, tid in enumerate(track_ids)]


def _fill_entity(entity: SceneEntity, cols: dict[str, list], r: int, t: int, entity_id: str) -> None:
    entity.timestamp.FromNanoseconds(t)
    entity.frame_id = topics.MAP_FRAME
    entity.id = entity_id
    meta = {
        "class": cols["class"][r], "score": repr(float(cols["score"][r])), "source": cols["source"][r],
        "heading_source": cols["heading_source"][r], "num_points": str(int(cols["num_points"][r])),
        "track_id": cols["track_id"][r], "vx": repr(float(cols["vx"][r])), "vy": repr(float(cols["vy"][r])),
        "attribute": cols["attribute"][r] or "",
    }
    for key, value in meta.items():
        kv = entity.metadata.add()
        kv.key, kv.value = key, value
    colour = class_colour(cols["class"][r], BOX_ALPHA)
    yaw = float(cols["yaw"][r])
    cube = entity.cubes.add()
    cube.pose.position.x, cube.pose.position.y, cube.pose.position.z = cols["x"][r], cols["y"][r], cols["z"][r]
    cube.pose.orientation.w, cube.pose.orientation.z = math.cos(yaw / 2), math.sin(yaw / 2)
    cube.size.x, cube.size.y, cube.size.z = cols["length"][r], cols["width"][r], cols["height"][r]
    cube.color.r, cube.color.g, cube.color.b, cube.color.a = colour
    text = entity.texts.add()
    text.pose.position.x, text.pose.position.y = cols["x"][r], cols["y"][r]
    text.pose.position.z = cols["z"][r] + cols["height"][r] / 2 + TEXT_FONT_SIZE_M
    text.pose.orientation.w = 1.0
    text.billboard = True
    text.font_size = TEXT_FONT_SIZE_M
    text.color.r, text.color.g, text.color.b, text.color.a = colour[:3] + (1.0,)
    text.text = f"{cols['class'][r]} {float(cols['score'][r]):.2f}"


def read_pseudo_labels(path: str | Path, *, topic: str = PSEUDO_LABELS_TOPIC, scene: str | None = None) -> pa.Table:
    """The boxes of an exported file's `topic` as a BOX_SCHEMA table (the inverse of the export).

    Args:
        path: An MCAP written by `export_foxglove`.
        topic: The pseudo-label topic.
        scene: Value of the `scene` column (default: the log's scene name, `SceneLog.name`).

    Returns:
        Boxes in keyframe order, entities in stored order; `frame` from the update's log time,
        `timestamp` the keyframe LiDAR time, yaw in (-pi, pi].

    Raises:
        SensorLogError: the file is not a valid cm3d log, lacks `topic`, or an update's time is
            not a keyframe time.
    """
    path = as_path(path)
    with SceneLog(path) as log:
        if topic not in log.topics:
            raise SensorLogError(path, "the file has no pseudo-label topic", topic=topic)
        frame_of = {kf.lidar_timestamp_ns: kf.index for kf in log.info.keyframes}
        scene = scene if scene is not None else log.name
    cols: dict[str, list] = {name: [] for name in BOX_SCHEMA.names}
    with open_for_reading(path) as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, _channel, message, update in reader.iter_decoded_messages(topics=[topic]):
            if message.log_time not in frame_of:
                raise SensorLogError(path, "an update is not at a keyframe's LiDAR time", topic=topic, timestamp_ns=message.log_time)
            for entity in update.entities:
                _append_entity(cols, entity, frame_of[message.log_time], message.log_time)
    if not cols["x"]:
        return empty_boxes()
    cols["scene"] = [scene] * len(cols["x"])
    return boxes_table(cols)


def _append_entity(cols: dict[str, list], entity: SceneEntity, frame: int, t: int) -> None:
    meta = {kv.key: kv.value for kv in entity.metadata}
    for cube in entity.cubes:
        p, q = cube.pose.position, cube.pose.orientation
        values = {
            "frame": frame, "timestamp": t, "class": meta.get("class", ""), "score": float(meta.get("score", "nan")),
            "x": p.x, "y": p.y, "z": p.z, "length": cube.size.x, "width": cube.size.y, "height": cube.size.z,
            "yaw": quat_to_yaw([q.w, q.x, q.y, q.z]), "vx": float(meta.get("vx", "nan")), "vy": float(meta.get("vy", "nan")),
            "source": meta.get("source", ""), "track_id": meta.get("track_id", ""),
            "heading_source": meta.get("heading_source", ""), "num_points": int(meta.get("num_points", "-1")),
            "attribute": meta.get("attribute", ""),
        }
        for key, value in values.items():
            cols[key].append(value)
