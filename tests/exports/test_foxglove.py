"""The Foxglove export: every input record copied as is, boxes round-trip, atomic writes."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from cm3d_pipeline.boxes import boxes_table, empty_boxes
from cm3d_pipeline.errors import SensorLogError
from cm3d_pipeline.exports import foxglove as fox
from cm3d_pipeline.exports.errors import ExportError
from cm3d_pipeline.exports.palette import CLASS_COLOURS_RGB, OTHER_COLOUR_RGB, class_colour
from cm3d_pipeline.geometry import make_transform
from cm3d_pipeline.sensors import SceneLogWriter
from cm3d_pipeline.sensors.reader import SceneLog
from tests.exports._helpers import log_ground_truth, noisy_boxes
from tests.tiny_logs import START_NS, tiny_camera, write_tiny_log


def _records(path: Path) -> dict:
    """Everything in an MCAP file, by topic, with raw bytes."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        channels = {ch.topic: (ch.message_encoding, dict(ch.metadata), summary.schemas[ch.schema_id].name,
                               summary.schemas[ch.schema_id].data) for ch in summary.channels.values()}
        messages: dict[str, list] = {}
        for _s, ch, msg in reader.iter_messages(log_time_order=True):
            messages.setdefault(ch.topic, []).append((msg.log_time, msg.publish_time, msg.sequence, msg.data))
        metadata = sorted((r.name, sorted(r.metadata.items())) for r in reader.iter_metadata())
        return {"channels": channels, "messages": messages, "metadata": metadata, "schemas": len(summary.schemas),
                "chunks": len(summary.chunk_indexes), "compression": {c.compression for c in summary.chunk_indexes}}


def _updates(path: Path, topic: str = fox.PSEUDO_LABELS_TOPIC) -> list:
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [(m.log_time, u) for _s, _c, m, u in reader.iter_decoded_messages(topics=[topic])]


def _tiny_boxes(log: Path) -> pa.Table:
    with SceneLog(log) as scene:
        t = [kf.lidar_timestamp_ns for kf in scene.info.keyframes]
    return boxes_table({
        "scene": "tiny-0000", "frame": [0, 0, 2], "timestamp": [t[0], t[0], t[2]],
        "x": [1.0, 2.0, 3.0], "y": [0.0, 1.0, -2.0], "z": [0.5, 0.6, 0.7], "length": [4.5, 0.8, 10.0],
        "width": [1.8, 0.6, 2.5], "height": [1.5, 1.7, 3.0], "yaw": [0.3, -2.0, 3.0],
        "class": ["car", "pedestrian", "object"], "score": [0.9, 0.125, 0.5], "vx": [np.nan, 1.5, 0.0],
        "vy": [0.0, -0.25, 0.0], "source": ["cm3d", "cm3d", "lidar"], "heading_source": ["lane", "fixed_no_lane", ""],
        "num_points": [30, 4, 0], "track_id": ["", "", "t-7"], "attribute": ["vehicle.moving", "", ""],
    })


def _assert_same_boxes(a: pa.Table, b: pa.Table) -> None:
    assert a.num_rows == b.num_rows
    for name in a.column_names:
        x, y = a.column(name).to_pylist(), b.column(name).to_pylist()
        if isinstance(x[0], float):
            np.testing.assert_allclose(np.asarray(x, float), np.asarray(y, float), rtol=0, atol=1e-12, err_msg=name)
        else:
            assert x == y, name


def test_boxes_round_trip_and_every_input_record_is_copied(tiny_log: Path, tmp_path: Path) -> None:
    boxes = _tiny_boxes(tiny_log)
    out = fox.export_foxglove(tiny_log, boxes, tmp_path / "out" / "tiny-0000_pseudo_labels.mcap")
    assert out == tmp_path / "out" / "tiny-0000_pseudo_labels.mcap"
    assert out.stat().st_mode == tiny_log.stat().st_mode  # umask honoured, not a temp file's 0600
    _assert_same_boxes(fox.read_pseudo_labels(out), boxes)

    src, dst = _records(tiny_log), _records(out)
    assert dst["metadata"] == src["metadata"]
    assert {k: v for k, v in dst["channels"].items() if k != "/pseudo_labels"} == src["channels"]
    assert {k: v for k, v in dst["messages"].items() if k != "/pseudo_labels"} == src["messages"]
    assert dst["schemas"] == src["schemas"]  # the log's own foxglove.SceneUpdate schema is reused
    assert dst["channels"]["/pseudo_labels"][:3] == ("protobuf", {}, "foxglove.SceneUpdate")
    assert src["compression"] == {"zstd"} and dst["compression"] == {"lz4"}  # JPEG-heavy chunks: LZ4 copies 2.3x faster

    with SceneLog(tiny_log) as a, SceneLog(out) as b:
        assert b.info == a.info and "/pseudo_labels" in b.topics
        ka, kb = a.keyframe(1), b.keyframe(1)
        np.testing.assert_array_equal(kb.sweep.points, ka.sweep.points)
        # Same boxes; the `scene` column is the file stem, which differs for the export file.
        assert kb.annotations.drop_columns(["scene"]).equals(ka.annotations.drop_columns(["scene"]))
        assert kb.images["CAM_FRONT"].data == ka.images["CAM_FRONT"].data


def test_one_update_per_keyframe_with_cubes_coloured_by_class(tiny_log: Path, tmp_path: Path) -> None:
    boxes = _tiny_boxes(tiny_log)
    out = fox.export_foxglove(tiny_log, boxes, tmp_path / "x.mcap")
    updates = _updates(out)
    with SceneLog(tiny_log) as log:
        assert [t for t, _ in updates] == [kf.lidar_timestamp_ns for kf in log.info.keyframes]
    assert [len(u.entities) for _, u in updates] == [2, 0, 1]  # keyframe 1 has no boxes: deletion only
    assert all(len(u.deletions) == 1 and u.deletions[0].type == 1 for _, u in updates)  # ALL: stale boxes go
    car = updates[0][1].entities[0]
    assert car.frame_id == "map" and car.id == "box-0" and updates[2][1].entities[0].id == "t-7"
    cube = car.cubes[0]
    assert (cube.size.x, cube.size.y, cube.size.z) == (4.5, 1.8, 1.5)
    assert (cube.pose.position.x, cube.pose.position.y, cube.pose.position.z) == (1.0, 0.0, 0.5)
    q = cube.pose.orientation
    assert (q.w, q.x, q.y, q.z) == pytest.approx((math.cos(0.15), 0.0, 0.0, math.sin(0.15)))
    assert (cube.color.r, cube.color.g, cube.color.b) == pytest.approx(tuple(c / 255 for c in CLASS_COLOURS_RGB["car"]))
    meta = {kv.key: kv.value for kv in car.metadata}
    assert meta["class"] == "car" and float(meta["score"]) == 0.9 and meta["source"] == "cm3d"
    assert meta["heading_source"] == "lane" and meta["num_points"] == "30"
    assert car.texts[0].text == "car 0.90"
    other = updates[2][1].entities[0].cubes[0].color
    assert (other.r, other.g, other.b) == pytest.approx(tuple(c / 255 for c in OTHER_COLOUR_RGB))


def test_palette_covers_the_ten_classes_with_distinct_colours() -> None:
    assert len(set(CLASS_COLOURS_RGB.values())) == 10
    assert class_colour("barrier", 0.25) == pytest.approx((112 / 255, 128 / 255, 144 / 255, 0.25))


def test_no_boxes_gives_empty_updates(tiny_log: Path, tmp_path: Path) -> None:
    out = fox.export_foxglove(tiny_log, empty_boxes(), tmp_path / "e.mcap")
    assert [len(u.entities) for _, u in _updates(out)] == [0, 0, 0]
    assert fox.read_pseudo_labels(out).num_rows == 0


def _bare_log(path: Path) -> Path:
    """A log without map and annotations: no foxglove.SceneUpdate schema to reuse."""
    with SceneLogWriter(path, scene_name="bare", dataset="tiny", cameras=[tiny_camera()], T_ego_from_lidar=np.eye(4)) as w:
        w.write_sweep(START_NS, np.zeros((5, 4), np.float32), make_transform(np.eye(3), [0.0, 0.0, 0.0]))
        w.add_keyframe("bare-kf0", START_NS, {"CAM_FRONT": None})
    return path


def test_schema_comes_from_foxglove_schemas_when_the_log_has_none(tmp_path: Path) -> None:
    log = _bare_log(tmp_path / "bare.mcap")
    assert "foxglove.SceneUpdate" not in {c[2] for c in _records(log)["channels"].values()}
    boxes = boxes_table({"scene": "bare", "frame": [0], "timestamp": [START_NS], "x": [1.0], "y": [2.0], "z": [0.5],
                         "length": [4.0], "width": [2.0], "height": [1.5], "yaw": [-0.5], "class": ["truck"]})
    out = fox.export_foxglove(log, boxes, tmp_path / "bare_pseudo_labels.mcap")
    assert _records(out)["schemas"] == _records(log)["schemas"] + 1
    _assert_same_boxes(fox.read_pseudo_labels(out), boxes)


def test_synthetic_scene_round_trip(synth_log: Path, tmp_path: Path) -> None:
    boxes = noisy_boxes(log_ground_truth(synth_log))
    out = fox.export_foxglove(synth_log, boxes, tmp_path / "synth-0000_pseudo_labels.mcap")
    _assert_same_boxes(fox.read_pseudo_labels(out), boxes)
    with SceneLog(out) as log:
        assert log.info.has_instances and len(log.keyframe(0).images) == 6


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"frame": [0, 0, 3]}, "row 2 has frame 3; the scene has 3 keyframes"),
        ({"scene": "other"}, r"rows of scenes \['other'\] do not belong"),
        ({"x": [1.0, np.nan, 3.0]}, "row 1 has non-finite geometry"),
    ],
)
def test_bad_boxes_fail_and_leave_no_file(tiny_log: Path, tmp_path: Path, change: dict, message: str) -> None:
    boxes = _tiny_boxes(tiny_log)
    for name, values in change.items():
        column = pa.array(values if isinstance(values, list) else [values] * boxes.num_rows, type=boxes.schema.field(name).type)
        boxes = boxes.set_column(boxes.schema.get_field_index(name), name, column)
    with pytest.raises(ExportError, match=message):
        fox.export_foxglove(tiny_log, boxes, tmp_path / "bad.mcap")
    assert list(tmp_path.iterdir()) == []


def test_refuses_to_overwrite_its_input_or_duplicate_the_topic(tiny_log: Path, tmp_path: Path) -> None:
    with pytest.raises(ExportError, match="overwrite its own input log"):
        fox.export_foxglove(tiny_log, empty_boxes(), tiny_log)
    with pytest.raises(ExportError, match="already has a /annotations topic"):
        fox.export_foxglove(tiny_log, empty_boxes(), tmp_path / "x.mcap", topic="/annotations")


def test_a_failed_write_keeps_the_previous_export(tiny_log: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = fox.export_foxglove(tiny_log, empty_boxes(), tmp_path / "t.mcap")
    before = target.read_bytes()

    def disk_full(src: Path, dst: Path, **_: object) -> int:  # stands in for the OS failing mid-write
        dst.write_bytes(b"\x89MCAP0\r\n partial")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(fox, "copy_with_channel", disk_full)
    with pytest.raises(OSError, match="No space left"):
        fox.export_foxglove(tiny_log, _tiny_boxes(tiny_log), target)
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["t.mcap"]


def test_a_corrupt_chunk_of_the_input_is_reported_with_the_file(tmp_path: Path) -> None:
    log = write_tiny_log(tmp_path / "logs" / "tiny-0000.mcap", num_keyframes=3, chunk_size=2048)
    data = bytearray(log.read_bytes())
    with open(log, "rb") as f:
        last = max(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    middle = last.chunk_start_offset + last.chunk_length // 2
    data[middle:middle + 16] = bytes(16)
    log.write_bytes(bytes(data))
    with pytest.raises(SensorLogError, match=f"file {log}: cannot copy the log's records"):
        fox.export_foxglove(log, empty_boxes(), tmp_path / "out" / "x.mcap")
    assert list((tmp_path / "out").iterdir()) == []
