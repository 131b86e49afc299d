"""labeling.checks: realistic keyframe tables pass; each corruption gives exactly its Problem rows."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from cm3d_pipeline.boxes import boxes_table
from cm3d_pipeline.classes import CLASSES
from cm3d_pipeline.labeling.checks import (
    Problem,
    check_boxes,
    check_detections,
    check_masks,
    check_points,
    check_subset,
    describe,
)
from cm3d_pipeline.labeling.config import NMS_THRESHOLDS_M2
from cm3d_pipeline.labeling.nms3d import nms_3d
from cm3d_pipeline.labeling.priors import load_shape_priors
from cm3d_pipeline.labeling.records import DETECTION_SCHEMA, decode_rle, encode_rle
from cm3d_pipeline.labeling.segmenters.base import box_masks, masks_table
from cm3d_pipeline.synth.config import SynthConfig
from cm3d_pipeline.synth.generate import build_scene

EGO = np.array([400.0, 1100.0, 1.8])  # LiDAR position, global frame; the ground is at z = 0
PRIORS = load_shape_priors()
W, H = 800, 450


def _boxes() -> pa.Table:
    """Lifted-looking boxes around EGO: prior sizes, bottoms on the ground, rows 2 and 5 cars."""
    classes = ["pedestrian", "truck", "car", "traffic_cone", "barrier", "car"]
    lwh = PRIORS.lwh(classes)
    rng = np.random.default_rng(3)
    xy = EGO[:2] + rng.uniform(-40, 40, (len(classes), 2))
    return boxes_table({"scene": "synth-0000", "frame": 3, "class": classes, "score": rng.uniform(0.1, 1, len(classes)),
                        "x": xy[:, 0], "y": xy[:, 1], "z": lwh[:, 2] / 2 + rng.uniform(-0.2, 0.2, len(classes)),
                        "length": lwh[:, 0], "width": lwh[:, 1], "height": lwh[:, 2],
                        "yaw": rng.uniform(-np.pi, np.pi, len(classes)), "source": "cm3d"})


def _set(table: pa.Table, name: str, row: int, value: object) -> pa.Table:
    values = table.column(name).to_pylist()
    values[row] = value
    i = table.schema.get_field_index(name)
    return table.set_column(i, table.schema.field(i), pa.array(values, table.schema.field(i).type))


def _check(table: pa.Table, **kwargs: object) -> list[Problem]:
    args = {"ego_xyz": EGO, "max_range_m": 100.0, "ground_z": 0.0, "priors": PRIORS} | kwargs
    return check_boxes(table, **args)


def _rows(problems: list[Problem]) -> list[tuple[int, str]]:
    return [(p.row, p.field) for p in problems]


def test_realistic_boxes_pass() -> None:
    assert _check(_boxes()) == []
    assert _check(_boxes().slice(0, 0)) == []


def test_synthetic_ground_truth_passes() -> None:
    scene = build_scene(SynthConfig().with_overrides(num_keyframes=1), 3, "synth-0000")
    t = scene.keyframe_times_ns[0]
    b, v = scene.object_boxes(t), scene.object_velocities(t)
    gt = boxes_table({"class": [tr.cls for tr in scene.tracks], "x": b.centre[:, 0], "y": b.centre[:, 1],
                      "z": b.centre[:, 2], "length": b.size[:, 0], "width": b.size[:, 1], "height": b.size[:, 2],
                      "yaw": b.yaw, "vx": v[:, 0], "vy": v[:, 1]})
    assert gt.num_rows > 20
    for table in ("llm", "dataset_mean"):
        assert check_boxes(gt, ego_xyz=scene.ego_pose(t)[:3, 3], max_range_m=80.0, ground_z=0.0,
                           priors=load_shape_priors(table)) == []


@pytest.mark.parametrize(("name", "value", "expected"), [
    ("x", float("nan"), [(2, "x")]),                 # NaN centre: no range or ground problem on top
    ("x", EGO[0] + 200.0, [(2, "xy")]),              # 200 m away
    ("z", -3.0, [(2, "z")]),                         # bottom 3.7 m below the ground
    ("z", 9.0, [(2, "z")]),                          # floating, bottom 8.3 m above the ground
    ("length", 30.0, [(2, "length")]),               # a 30 m car (prior 4.5 m x/÷ 3)
    ("width", 0.3, [(2, "width")]),                  # a 0.3 m wide car
    ("height", -1.0, [(2, "height")]),               # non-positive size: no prior or ground problem on top
    ("yaw", float("inf"), [(2, "yaw")]),
    ("score", float("nan"), [(2, "score")]),
    ("score", -0.5, [(2, "score")]),
    ("vx", float("inf"), [(2, "vx")]),
    ("vy", float("nan"), []),                        # unknown velocity (ground truth) is allowed
    ("class", "tree", [(2, "class")]),               # no prior for "tree", so no size problem
])
def test_each_box_corruption_gives_its_problem(name: str, value: object, expected: list[tuple[int, str]]) -> None:
    assert _rows(_check(_set(_boxes(), name, 2, value))) == expected


def test_problem_messages_name_box_class_and_value() -> None:
    (problem,) = _check(_set(_boxes(), "length", 2, 30.0))
    assert problem.message == "box 2 (car) length 30 m is outside [1.5, 13.5] m (prior 4.5 m x/÷ 3)"
    (problem,) = _check(_set(_boxes(), "class", 2, "tree"))
    assert problem.message == "box 2 (tree) class 'tree' is not valid"


def test_class_agnostic_object_boxes_need_explicit_classes() -> None:
    bev = _set(_boxes(), "class", 1, "object")
    assert _rows(_check(bev)) == [(1, "class")]
    assert _check(bev, classes=(*CLASSES, "object")) == []
    assert _rows(_check(_boxes(), classes=("car",))) == [(0, "class"), (1, "class"), (3, "class"), (4, "class")]


def test_priors_as_a_wlh_mapping_and_size_factor() -> None:
    long_car = _set(_boxes(), "length", 5, 10.0)
    assert _check(long_car) == []  # within 4.5 m x 3
    assert _rows(_check(long_car, priors={"car": (1.8, 4.5, 1.4)}, size_factor=2.0)) == [(5, "length")]
    assert _check(long_car, priors=None, size_factor=2.0) == []
    with pytest.raises(ValueError, match="size_factor"):
        _check(_boxes(), size_factor=1.0)


def test_ground_per_box_and_road_grade() -> None:
    # box 2 90 m away with its bottom 4 m below the ego's ground
    boxes = _set(_set(_set(_boxes(), "x", 2, EGO[0] + 90.0), "y", 2, EGO[1]), "z", 2, -3.3)
    assert _rows(_check(boxes)) == [(2, "z")]
    assert _check(boxes, max_grade=0.05) == []  # a 5 % grade allows 1 + 4.5 m there
    ground = np.zeros(boxes.num_rows)
    ground[2] = -4.0
    assert _check(boxes, ground_z=ground) == []


def test_missing_column_is_a_table_problem() -> None:
    assert check_boxes(_boxes().drop_columns(["yaw"]), ego_xyz=EGO, max_range_m=100.0, ground_z=0.0) == [
        Problem(-1, "yaw", "table has no column 'yaw'")]


def _detections() -> pa.Table:
    """Three 2D boxes in two cameras of 800 x 450 images, as a detector stores them."""
    rows = {"scene": ["synth-0000"] * 3, "frame": [3] * 3, "camera": ["CAM_FRONT", "CAM_FRONT", "CAM_BACK"],
            "image_width": [W] * 3, "image_height": [H] * 3, "x1": [10.0, 600.2, 0.0], "y1": [200.0, 180.5, 30.0],
            "x2": [120.0, 800.0, 55.5], "y2": [330.0, 260.0, 449.9], "class": ["car", "truck", "pedestrian"],
            "score": [0.9, 0.42, 0.11], "prompt": ["car", "truck", "person"], "source": ["coco-ssd"] * 3}
    return pa.table(rows, schema=DETECTION_SCHEMA)


SIZES = {"CAM_FRONT": (W, H), "CAM_BACK": (W, H)}


def test_realistic_detections_pass() -> None:
    assert check_detections(_detections()) == []
    assert check_detections(_detections(), SIZES) == []
    assert check_detections(_set(_detections(), "x2", 1, W + 0.9)) == []  # 1 px tolerance


@pytest.mark.parametrize(("name", "value", "expected"), [
    ("x2", W + 5.0, [(1, "x2")]),              # outside the image
    ("y1", -2.0, [(1, "y1")]),
    ("x1", 800.0, [(1, "x2")]),                # x1 == x2: empty box
    ("y1", float("nan"), [(1, "y1")]),
    ("score", 1.2, [(1, "score")]),
    ("score", float("nan"), [(1, "score")]),
    ("class", "tree", [(1, "class")]),
    ("image_width", 0, [(1, "image_width")]),  # no size, so no bounds check
])
def test_each_detection_corruption_gives_its_problem(name: str, value: object, expected: list[tuple[int, str]]) -> None:
    assert _rows(check_detections(_set(_detections(), name, 1, value), SIZES)) == expected


def test_detections_against_the_logs_image_sizes() -> None:
    # stored at 800 x 450 but the log's CAM_FRONT is 1600 x 900: both its rows are flagged
    problems = check_detections(_detections(), {"CAM_FRONT": (1600, 900)})
    assert _rows(problems) == [(0, "image_width"), (1, "image_width")]
    assert "differs from the log's CAM_FRONT image, 1600 x 900 px" in problems[0].message
    # bounds follow the log's size where it is given: 820 px fits a 1600 px wide CAM_FRONT
    wide = _set(_detections(), "x2", 1, 820.0)
    assert _rows(check_detections(wide)) == [(1, "x2")]
    assert _rows(check_detections(wide, {"CAM_FRONT": (1600, 900)})) == [(0, "image_width"), (1, "image_width")]


def _masks() -> pa.Table:
    dets = _detections()
    boxes = np.stack([dets.column(c).to_numpy() for c in ("x1", "y1", "x2", "y2")], 1)
    return masks_table(dets, list(box_masks(boxes, H, W)), "box")


def _set_rle(table: pa.Table, row: int, runs: list[int]) -> pa.Table:
    values = table.column("mask_rle").to_pylist()
    values[row] = runs
    i = table.schema.get_field_index("mask_rle")
    return table.set_column(i, table.schema.field(i), pa.array(values, table.schema.field(i).type))


def test_realistic_masks_pass() -> None:
    assert check_masks(_masks(), SIZES) == []
    assert check_masks(_masks(), SIZES, box_tolerance_px=0.0) == []


def test_empty_mask_is_allowed() -> None:
    empty = _set(_set_rle(_masks(), 1, [W * H]), "mask_area", 1, 0)
    assert check_masks(empty, SIZES, box_tolerance_px=0.0) == []


def test_mask_corruptions() -> None:
    runs = _masks().column("mask_rle")[1].as_py()
    short = _set_rle(_masks(), 1, runs[:-1] + [runs[-1] - 5])  # 5 pixels short of 800 x 450
    (problem,) = check_masks(short, SIZES)
    assert (problem.row, problem.field) == (1, "mask_rle")
    assert problem.message == "mask 1 (truck, CAM_FRONT) mask_rle runs sum to 359995 px, expected 800 x 450 = 360000"
    assert _rows(check_masks(_set_rle(_masks(), 1, [-5] + runs[:-1] + [runs[-1] + 5]), SIZES)) == [(1, "mask_rle")]
    assert _rows(check_masks(_set_rle(_masks(), 1, None), SIZES)) == [(1, "mask_rle")]
    assert _rows(check_masks(_set(_masks(), "mask_area", 2, 7), SIZES)) == [(2, "mask_area")]
    assert _rows(check_masks(_set(_masks(), "x2", 0, 900.0), SIZES)) == [(0, "x2")]  # the detection rules apply


def test_mask_outside_its_box_only_when_asked() -> None:
    swapped = _set_rle(_masks(), 0, _masks().column("mask_rle")[2].as_py())  # row 0 gets row 2's mask
    swapped = _set(swapped, "mask_area", 0, _masks().column("mask_area")[2].as_py())
    assert check_masks(swapped, SIZES) == []
    assert _rows(check_masks(swapped, SIZES, box_tolerance_px=2.0)) == [(0, "mask_rle")]


def test_mask_extent_from_runs_matches_decoding() -> None:
    """The run-based extent (no decoding) against decode_rle: exact boxes pass, 1 px tighter fails."""
    rng = np.random.default_rng(5)
    masks, boxes = [], []
    for _ in range(12):  # blobs, some taller than the image so runs span columns
        m = np.zeros((40, 60), dtype=bool)
        r0, c0 = rng.integers(0, 30), rng.integers(0, 50)
        m[r0:r0 + rng.integers(1, 45), c0:c0 + rng.integers(1, 12)] = True
        m[rng.integers(0, 40, 3), rng.integers(0, 60, 3)] = True
        vv, uu = np.nonzero(decode_rle(encode_rle(m), 40, 60))
        masks.append(m)
        boxes.append([uu.min(), vv.min(), uu.max() + 1, vv.max() + 1])
    boxes = np.asarray(boxes, dtype=np.float64)
    rows = {f.name: [] for f in DETECTION_SCHEMA}
    for b in boxes:
        for name, value in {"scene": "s", "frame": 0, "camera": "CAM", "image_width": 60, "image_height": 40,
                            "x1": b[0], "y1": b[1], "x2": b[2], "y2": b[3], "class": "car", "score": 0.5,
                            "prompt": "", "source": "test"}.items():
            rows[name].append(value)
    dets = pa.table(rows, schema=DETECTION_SCHEMA)
    assert check_masks(masks_table(dets, masks, "test"), box_tolerance_px=0.0) == []
    for k, name in enumerate(("x1", "y1", "x2", "y2")):
        tighter = boxes[:, k] + (0.6 if k < 2 else -0.6)
        table = masks_table(dets.set_column(dets.schema.get_field_index(name), name, pa.array(tighter)), masks, "test")
        found = [p.row for p in check_masks(table, box_tolerance_px=0.0) if p.field == "mask_rle"]
        assert found == list(range(len(masks))), name


def test_nms_output_is_a_subset_of_its_input() -> None:
    rng = np.random.default_rng(7)
    boxes = _boxes()
    near = boxes_table({**{c: boxes.column(c).to_numpy() + rng.normal(0, 0.2, boxes.num_rows) if c in ("x", "y")
                           else boxes.column(c).to_numpy(zero_copy_only=False) for c in
                           ("x", "y", "z", "length", "width", "height", "yaw", "score")},
                        "class": boxes.column("class").to_pylist()})
    inputs = pa.concat_tables([boxes, near])
    output = nms_3d(inputs, NMS_THRESHOLDS_M2)
    assert 0 < output.num_rows < inputs.num_rows
    assert check_subset(output, inputs) == []
    assert check_subset(output.slice(0, 0), inputs) == []
    assert check_subset(_set(output, "yaw", 1, output.column("yaw")[1].as_py() + 2 * np.pi), inputs) == []
    moved = _set(output, "x", 1, output.column("x")[1].as_py() + 0.01)
    (problem,) = check_subset(moved, inputs)
    assert problem.row == 1 and problem.message.startswith(f"box 1 ({output.column('class')[1]}) at (")
    assert _rows(check_subset(_set(output, "class", 0, "bus"), inputs)) == [(0, "row")]
    assert _rows(check_subset(output, inputs.slice(0, 0))) == [(r, "row") for r in range(output.num_rows)]


def test_points() -> None:
    pts = np.random.default_rng(1).normal(0, 10, (1000, 5)).astype(np.float32)
    assert check_points(pts) == []
    assert check_points(np.zeros((0, 5), np.float32)) == []
    pts[[17, 40], 2] = np.nan
    pts[99, 4] = np.inf
    assert check_points(pts) == [
        Problem(17, "z", "2 points have a non-finite z (first: point 17, nan)"),
        Problem(99, "time_lag_s", "1 point has a non-finite time_lag_s (first: point 99, inf)"),
    ]
    assert _rows(check_points(pts[:, :4])) == [(-1, "shape")]
    assert _rows(check_points(np.zeros((3, 5), np.int32))) == [(-1, "dtype")]


def test_describe_names_asset_frame_and_boxes() -> None:
    bad = _set(_set(_boxes(), "length", 2, 30.0), "class", 4, "tree")
    text = describe(_check(bad), asset="fused_pseudo_labels", scene="synth-0000", frame=3)
    assert text == ("fused_pseudo_labels synth-0000 frame 3: 2 problems: box 2 (car) length 30 m is outside "
                    "[1.5, 13.5] m (prior 4.5 m x/÷ 3); box 4 (tree) class 'tree' is not valid")
    many = [Problem(r, "x", f"box {r} (car) x nan is not finite") for r in range(8)]
    text = describe(many, asset="a", scene="s", frame=0, limit=2)
    assert text == ("a s frame 0: 8 problems: box 0 (car) x nan is not finite; box 1 (car) x nan is not finite; "
                    "and 6 more")
    assert describe([], asset="nms_cuboids", scene="s", frame=1) == "nms_cuboids s frame 1: no problems"
