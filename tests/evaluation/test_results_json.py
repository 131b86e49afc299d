"""BOX_SCHEMA tables <-> nuScenes results / ground-truth JSON, and the atomic writer."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pytest

from cm3d_pipeline.boxes import boxes_table
from cm3d_pipeline.evaluation.errors import EvaluationInputError
from cm3d_pipeline.evaluation.results_json import (
    SampleRecord,
    boxes_to_ground_truth,
    boxes_to_results,
    results_to_boxes,
    write_json_atomic,
)

SAMPLES = [
    SampleRecord("tok-0", "scene-1", 0, 1_000, (10.0, 20.0, 1.0)),
    SampleRecord("tok-1", "scene-1", 1, 2_000, (11.0, 21.0, 1.0)),
    SampleRecord("tok-2", "scene-2", 0, 3_000, (12.0, 22.0, 1.0)),  # no boxes
]
COLUMNS = ("scene", "frame", "timestamp", "class", "score", "x", "y", "z", "length", "width", "height",
           "yaw", "vx", "vy", "num_points", "attribute")


def _table() -> pa.Table:
    rng = np.random.default_rng(0)
    n = 7
    return boxes_table({
        "scene": ["scene-1"] * n, "frame": [0, 0, 0, 1, 1, 1, 1], "timestamp": [1_000] * 3 + [2_000] * 4,
        "class": ["car", "pedestrian", "barrier", "car", "truck", "bicycle", "traffic_cone"],
        "score": rng.random(n), "x": rng.uniform(0, 50, n), "y": rng.uniform(0, 50, n), "z": rng.uniform(0, 2, n),
        "length": rng.uniform(1, 5, n), "width": rng.uniform(0.5, 2, n), "height": rng.uniform(1, 3, n),
        "yaw": rng.uniform(-3.1, 3.1, n), "vx": rng.normal(size=n), "vy": rng.normal(size=n),
        "num_points": [5, 0, -1, 9, 3, 2, 1],
        "attribute": ["vehicle.parked", "pedestrian.standing", "", "vehicle.moving", "vehicle.stopped",
                      "cycle.with_rider", ""],
    })


def _assert_same(a: pa.Table, b: pa.Table, columns=COLUMNS) -> None:
    for name in columns:
        x, y = a.column(name).to_pylist(), b.column(name).to_pylist()
        if isinstance(x[0], float):
            np.testing.assert_allclose(x, y, atol=1e-12, err_msg=name)
        else:
            assert x == y, name


def test_results_round_trip():
    table = _table()
    doc = boxes_to_results(table, SAMPLES, meta={"use_lidar": True})
    assert list(doc["results"]) == ["tok-0", "tok-1", "tok-2"] and doc["results"]["tok-2"] == []
    box = doc["results"]["tok-0"][0]
    assert box["size"] == [table["width"][0].as_py(), table["length"][0].as_py(), table["height"][0].as_py()]
    np.testing.assert_allclose(box["rotation"], [np.cos(table["yaw"][0].as_py() / 2), 0, 0,
                                                 np.sin(table["yaw"][0].as_py() / 2)])
    back = results_to_boxes(json.loads(json.dumps(doc)), SAMPLES, source="cm3d")
    _assert_same(table, back, [c for c in COLUMNS if c != "num_points"])
    assert set(back.column("source").to_pylist()) == {"cm3d"}
    assert back.column("num_points").to_pylist() == [-1] * 7  # results files carry no points


def test_ground_truth_round_trip_with_unknown_velocity():
    table = _table()
    vx = table.column("vx").to_numpy().copy()
    vx[2] = np.nan
    table = table.set_column(table.schema.get_field_index("vx"), "vx", pa.array(vx))
    doc = boxes_to_ground_truth(table, SAMPLES)
    assert doc["ego_translation"]["tok-2"] == [12.0, 22.0, 1.0]
    assert doc["results"]["tok-1"][0]["ego_translation"] == [11.0, 21.0, 1.0]
    assert doc["results"]["tok-0"][2]["velocity"][0] is None
    text = json.dumps(doc, allow_nan=False)  # strict JSON
    back = results_to_boxes(json.loads(text), SAMPLES, ground_truth=True)
    _assert_same(table, back, [c for c in COLUMNS if c != "vx"])
    assert np.isnan(back.column("vx").to_numpy()[2])


def test_rows_of_unknown_samples_are_rejected():
    with pytest.raises(EvaluationInputError, match=r"row 0 \(scene 'scene-1', frame 0\) belongs to no given sample"):
        boxes_to_results(_table(), SAMPLES[2:])
    with pytest.raises(EvaluationInputError, match="sample token has no SampleRecord"):
        results_to_boxes(boxes_to_results(_table(), SAMPLES), SAMPLES[1:])


def test_invalid_values_are_caught_on_write():
    table = _table()
    bad = table.set_column(table.schema.get_field_index("class"), "class", pa.array(["cyclist"] + ["car"] * 6))
    with pytest.raises(EvaluationInputError, match="unknown class"):
        boxes_to_results(bad, SAMPLES)


def test_without_sample_records_the_token_is_the_scene():
    back = results_to_boxes(boxes_to_results(_table(), SAMPLES))
    assert back.column("scene").to_pylist()[0] == "tok-0" and back.column("frame").to_pylist()[0] == -1


def test_write_json_atomic(tmp_path):
    target = tmp_path / "sub" / "m.json"
    write_json_atomic(target, {"a": 1})
    write_json_atomic(target, {"a": 2})
    assert json.loads(target.read_text()) == {"a": 2}
    with pytest.raises(ValueError):
        write_json_atomic(target, {"a": float("nan")})
    assert json.loads(target.read_text()) == {"a": 2}
    assert [p.name for p in target.parent.iterdir()] == ["m.json"]
