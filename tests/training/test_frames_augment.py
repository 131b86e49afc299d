"""Training frames from the label store and the logs, augmentation, copy-paste, and bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest

from cm3d_pipeline.boxes import points_in_boxes
from cm3d_pipeline.evaluation.iou import bev_iou_matrix
from cm3d_pipeline.geometry import make_transform, quat_to_matrix
from cm3d_pipeline.labelstore import LabelStore
from cm3d_pipeline.synth.config import SynthConfig
from cm3d_pipeline.synth.generate import generate_scene
from cm3d_pipeline.training.augment import augment_frame, flip_frame, rotate_frame
from cm3d_pipeline.training.config import AugmentConfig
from cm3d_pipeline.training.copy_paste import ObjectDatabase, paste_objects
from cm3d_pipeline.training.dataset import TrainingDataset
from cm3d_pipeline.training.errors import TrainingDataError
from cm3d_pipeline.training.frames import FrameReader, FrameRef, boxes_from_lidar, boxes_to_lidar
from cm3d_pipeline.training.training_set import build_training_set
from tests.tiny_logs import keyframes_only
from tests.training._data import copy_root, tiny


def _counts(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    return points_in_boxes(points[:, :3], boxes[:, :3], boxes[:, 3:6], boxes[:, 6]).sum(axis=1)


def test_training_set_reads_every_keyframe_and_converts_boxes_to_the_lidar_frame(train_root: Path) -> None:
    config = tiny()
    data = build_training_set(train_root / "logs", train_root / "labels", "ground_truth_boxes", config)
    assert [str(r) for r in data.frames] == [f"synth-000{s}/00{k}" for s in range(2) for k in range(3)]
    ref = data.frames[0]
    gt = LabelStore(train_root / "labels").read("ground_truth_boxes", ref.scene, ref.key)
    known = gt.filter(pc.greater(gt.column("num_points"), 0))
    t = data.targets[ref]
    assert len(t.labels) == known.num_rows  # boxes without points are not targets
    assert data.stats.boxes_used == sum(len(data.targets[r].labels) for r in data.frames)
    # the boxes hold the points the log says they hold, in the frame the points are in
    points = data.reader.points(ref)
    keyframe_only = points[points[:, 4] == 0]
    counts = _counts(keyframe_only, t.boxes)
    assert np.abs(counts - known.column("num_points").to_numpy()).max() <= 2
    assert data.stats.ground_truth_only and data.stats.dropped_few_points > 0
    back = boxes_from_lidar(t.boxes, data.reader.pose(ref))
    assert np.allclose(back[:, 0], known.column("x").to_numpy(), atol=1e-3)


@pytest.mark.parametrize("q, yaw_tol", [([0.8, 0.0, 0.0, 0.6], 1e-6), ([0.99, 0.02, -0.03, 0.1], 5e-3)])
def test_lidar_frame_conversion_round_trips(q: list[float], yaw_tol: float) -> None:
    """Exact for an upright sensor; a 4-degree tilt projects headings with a few mrad of error."""
    rng = np.random.default_rng(0)
    T = make_transform(quat_to_matrix(np.array(q)), [100.0, -50.0, 2.0])
    table = pa.table({"x": rng.uniform(90, 110, 5), "y": rng.uniform(-60, -40, 5), "z": rng.uniform(0, 2, 5),
                      "length": [4.0] * 5, "width": [2.0] * 5, "height": [1.5] * 5, "yaw": rng.uniform(-3, 3, 5),
                      "vx": rng.normal(0, 3, 5), "vy": rng.normal(0, 3, 5)})
    lidar = boxes_to_lidar(table, T)
    back = boxes_from_lidar(lidar, T)
    for i, name in enumerate(("x", "y", "z")):
        assert np.allclose(back[:, i], table.column(name).to_numpy(), atol=1e-4)
    dyaw = np.angle(np.exp(1j * (back[:, 6] - table.column("yaw").to_numpy())))
    assert np.abs(dyaw).max() < yaw_tol
    assert np.allclose(np.hypot(lidar[:, 7], lidar[:, 8]), np.hypot(table.column("vx"), table.column("vy")), rtol=0.01)


def test_augmentation_moves_points_and_boxes_together(train_root: Path) -> None:
    data = build_training_set(train_root / "logs", train_root / "labels", "ground_truth_boxes", tiny())
    ref = data.frames[1]
    points, boxes = data.reader.points(ref), data.targets[ref].boxes
    before = _counts(points, boxes)
    full = AugmentConfig()  # the paper's ranges, every switch on
    for seed in range(4):
        p, b = augment_frame(points, boxes, np.random.default_rng(seed), full)
        assert np.array_equal(_counts(p, b), before)
    p, b = flip_frame(*flip_frame(points, boxes, across_x=True, across_y=True), across_x=True, across_y=True)
    assert np.allclose(p, points) and np.allclose(np.cos(b[:, 6]), np.cos(boxes[:, 6]), atol=1e-6)
    # rotating by 90 degrees turns a heading of 0 into pi/2 and moves +x to +y
    p, b = rotate_frame(points[:1], np.array([[1.0, 0, 0, 4, 2, 1, 0, 1, 0]], np.float32), np.pi / 2)
    assert np.allclose(b[0, [0, 1, 6, 7, 8]], [0, 1, np.pi / 2, 0, 1], atol=1e-6)


def test_augmentation_depends_only_on_seed_epoch_and_frame(train_root: Path) -> None:
    config = tiny(**{"augment.rotate_rad": 0.5, "augment.flip_x": True})
    data = build_training_set(train_root / "logs", train_root / "labels", "ground_truth_boxes", config)
    a = TrainingDataset(data.frames, data.targets, data.reader, config)
    b = TrainingDataset(data.frames, data.targets, data.reader, config)
    assert np.array_equal(a[(2, 5)].points.numpy(), b[(2, 5)].points.numpy())
    assert not np.array_equal(a[(2, 5)].points.numpy(), a[(2, 6)].points.numpy())


def test_copy_paste_adds_objects_without_overlaps(train_root: Path) -> None:
    config = tiny()
    data = build_training_set(train_root / "logs", train_root / "labels", "ground_truth_boxes", config)
    db = ObjectDatabase.build(data.frames, data.targets, data.reader.points, min_points=5)
    assert len(db) > 20 and all(len(o.points) >= 5 for objs in db.objects.values() for o in objs)
    ref = data.frames[0]
    t = data.targets[ref]
    points = data.reader.points(ref)
    objects = db.sample(t.boxes, {i: 3 for i in range(len(config.classes))}, np.random.default_rng(0), exclude=ref)
    assert objects and all(o.source != ref for o in objects)
    p, b, lab = paste_objects(points, t.boxes, t.labels, objects)
    assert len(b) == len(t.boxes) + len(objects) and len(lab) == len(b)
    bev = b[:, [0, 1, 3, 4, 6]].astype(np.float64)
    iou = bev_iou_matrix(bev, bev)
    np.fill_diagonal(iou, 0)
    assert iou[len(t.boxes):].max() == 0  # pasted boxes overlap nothing
    pasted = b[len(t.boxes):]
    assert np.array_equal(_counts(p, pasted), [len(o.points) for o in objects])


def test_classes_outside_the_detector_are_dropped_and_counted(train_root: Path, tmp_path: Path) -> None:
    root = copy_root(train_root, tmp_path / "r")
    store = LabelStore(root / "labels")
    for ref in (FrameRef("synth-0000", k) for k in range(3)):
        gt = store.read("ground_truth_boxes", ref.scene, ref.key)
        names = ["object" if c == "car" else c for c in gt.column("class").to_pylist()]
        store.write("pseudo", gt.set_column(gt.schema.get_field_index("class"), "class", pa.array(names)), ref.scene, ref.key)
    data = build_training_set(root / "logs", root / "labels", "pseudo", tiny())
    assert data.stats.dropped_by_class["object"] > 0
    assert all("car" != tiny().classes[i] for t in data.targets.values() for i in t.labels)


# -- bad input: a clear error before any training, naming what is wrong ---------------------------
def test_unknown_target_asset_lists_the_stored_box_assets(train_root: Path) -> None:
    with pytest.raises(TrainingDataError, match=r"'ground_truth_boxe'.*box assets stored .*: ground_truth_boxes"):
        build_training_set(train_root / "logs", train_root / "labels", "ground_truth_boxe", tiny())


def test_nan_box_names_the_frame_box_and_field(train_root: Path, tmp_path: Path) -> None:
    root = copy_root(train_root, tmp_path / "r")
    store = LabelStore(root / "labels")
    gt = store.read("ground_truth_boxes", "synth-0001", "002")
    width = gt.column("width").to_numpy().copy()
    width[4] = np.nan
    store.write("ground_truth_boxes", gt.set_column(gt.schema.get_field_index("width"), "width", pa.array(width)),
                "synth-0001", "002")
    with pytest.raises(TrainingDataError, match=r"frame synth-0001/002: box 4 has width=nan"):
        build_training_set(root / "logs", root / "labels", "ground_truth_boxes", tiny())


def test_frames_without_targets_are_named(train_root: Path, tmp_path: Path) -> None:
    root = copy_root(train_root, tmp_path / "r")
    (root / "labels" / "ground_truth_boxes" / "synth-0000" / "001.parquet").unlink()
    with pytest.raises(TrainingDataError, match=r"1 frames have no stored boxes \(synth-0000/001\)"):
        build_training_set(root / "logs", root / "labels", "ground_truth_boxes", tiny())


def test_a_scene_without_a_log_and_an_empty_training_set_fail(train_root: Path, tmp_path: Path) -> None:
    root = copy_root(train_root, tmp_path / "r")
    with pytest.raises(TrainingDataError, match=r"scene synth-0009: no sensor log"):
        build_training_set(root / "logs", root / "labels", "ground_truth_boxes", tiny(), scenes=["synth-0009"])
    store = LabelStore(root / "labels")
    for ref in (FrameRef("synth-0000", k) for k in range(3)):
        gt = store.read("ground_truth_boxes", ref.scene, ref.key)
        store.write("only_unknown", gt.set_column(gt.schema.get_field_index("class"), "class",
                                                  pa.array(["object"] * gt.num_rows)), ref.scene, ref.key)
    with pytest.raises(TrainingDataError, match=r"none of the 3 frames has a box of the detector's classes"):
        build_training_set(root / "logs", root / "labels", "only_unknown", tiny())


def test_a_log_whose_sweeps_are_its_keyframes_trains_on_each_keyframes_own_lidar(tmp_path: Path,
                                                                               caplog: pytest.LogCaptureFixture) -> None:
    """An extract without sweep files lists its keyframes, 0.5 s apart, as its sweeps: the reader
    takes each keyframe's own LiDAR (time lag 0) and says so once; a log with 10 Hz sweeps
    accumulates `data.num_sweeps` of them (lags 0, 0.1, 0.2 s)."""
    base = SynthConfig().with_overrides(num_keyframes=3, image_width=160, image_height=90)
    generate_scene(tmp_path / "keyframes-only.mcap", keyframes_only(base), 5, "keyframes-only")
    generate_scene(tmp_path / "swept.mcap", base, 5, "swept")
    data = tiny().data
    assert data.num_sweeps == 3
    reader = FrameReader(tmp_path, data)
    with caplog.at_level("WARNING"):
        lags = np.unique(reader.points(FrameRef("keyframes-only", 2))[:, 4])
        reader.points(FrameRef("keyframes-only", 1))
    assert lags.tolist() == [0.0]
    assert sum("lists no sweeps between its keyframes" in r.getMessage() for r in caplog.records) == 1
    np.testing.assert_allclose(np.unique(reader.points(FrameRef("swept", 2))[:, 4]), [0.0, 0.1, 0.2], atol=1e-6)
    reader.close()
