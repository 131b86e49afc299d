"""Masks: RLE round trip, erosion, box and GrabCut segmenters, mask tables, real-image overlap."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cm3d_pipeline.labeling.detectors import CameraView, Detections, detections_table
from cm3d_pipeline.labeling.records import MASK_SCHEMA, decode_rle, encode_rle
from cm3d_pipeline.labeling.segmenters import BoxSegmenter, GrabCutSegmenter, box_masks, erode_masks, masks_table
from cm3d_pipeline.sensors import SceneLog
from tests.labeling2d._real import object_pixels, visible_gt
from tests.tiny_logs import tiny_camera


def _reference_rle(mask: np.ndarray) -> list[int]:
    """COCO's uncompressed RLE by its definition: column-major runs, the first one background."""
    runs, value, count = [], False, 0
    for pixel in mask.reshape(-1, order="F"):
        if bool(pixel) != value:
            runs.append(count)
            value, count = bool(pixel), 0
        count += 1
    return runs + [count]


def test_rle_round_trip() -> None:
    rng = np.random.default_rng(0)
    for mask in (rng.random((7, 5)) > 0.5, np.ones((3, 4), bool), np.zeros((2, 2), bool)):
        runs = encode_rle(mask)
        assert runs.sum() == mask.size
        np.testing.assert_array_equal(decode_rle(runs, *mask.shape), mask)


def test_rle_sampled_decode_equals_nearest_resize_of_the_full_decode() -> None:
    import cv2

    from cm3d_pipeline.labeling.records import decode_rle_nearest

    rng = np.random.default_rng(2)
    for h, w, oh, ow in ((900, 1600, 216, 384), (37, 53, 11, 20), (20, 30, 40, 60), (5, 7, 5, 7)):
        mask = np.zeros((h, w), bool)
        y0, x0 = rng.integers(0, h // 2), rng.integers(0, w // 2)
        mask[y0:y0 + h // 3, x0:x0 + w // 4] = True
        mask |= rng.random((h, w)) < 0.02
        full = cv2.resize(decode_rle(encode_rle(mask), h, w).astype(np.uint8), (ow, oh), interpolation=cv2.INTER_NEAREST) > 0
        np.testing.assert_array_equal(decode_rle_nearest(encode_rle(mask), h, w, oh, ow), full)
    with pytest.raises(ValueError, match="expected 5 x 7"):
        decode_rle_nearest(np.array([3, 4]), 5, 7, 2, 2)


def test_rle_matches_the_definition_with_empty_columns_on_either_side() -> None:
    rng = np.random.default_rng(1)
    for _ in range(300):
        h, w = rng.integers(1, 12, 2)
        mask = rng.random((h, w)) < rng.random()
        mask[:, : rng.integers(0, w + 1)] = False  # background columns before the object
        mask[:, w - rng.integers(0, w + 1):] &= rng.random() < 0.5  # and, half the time, after it
        runs = encode_rle(mask)
        assert runs.dtype == np.int32 and runs.tolist() == _reference_rle(mask), mask


def test_erosion_3x3_one_iteration() -> None:
    m = np.zeros((1, 9, 9), bool)
    m[0, 2:7, 2:7] = True
    e = erode_masks(m, 1)
    assert e[0].sum() == 9 and e[0, 3:6, 3:6].all()
    assert erode_masks(m, 0)[0].sum() == 25 and erode_masks(m, 2)[0].sum() == 1
    edge = np.ones((1, 4, 4), bool)  # outside the image counts as background
    assert erode_masks(edge, 1)[0].sum() == 4


def test_box_segmenter_and_mask_table() -> None:
    image = np.zeros((20, 30, 3), np.uint8)
    boxes = np.array([[2.0, 3.0, 10.0, 8.0]])
    masks = BoxSegmenter().segment(image, boxes)
    assert masks.shape == (1, 20, 30) and masks[0].sum() == 8 * 5
    view = CameraView("s", 3, "CAM_FRONT", image, tiny_camera(), np.eye(4))
    dets = detections_table([view], [Detections(boxes, ("car",), np.array([0.5]), ("car",))], "test")
    table = masks_table(dets, list(masks), "box")
    assert table.schema == MASK_SCHEMA and table.column("mask_area").to_pylist() == [40]
    row = table.to_pylist()[0]
    assert (row["frame"], row["camera"], row["class"], row["prompt"], row["segmenter"]) == (3, "CAM_FRONT", "car", "car", "box")
    np.testing.assert_array_equal(decode_rle(row["mask_rle"], row["image_height"], row["image_width"]), masks[0])


def test_grabcut_finds_a_coloured_object_in_its_box() -> None:
    rng = np.random.default_rng(1)
    image = rng.integers(90, 140, (120, 160, 3)).astype(np.uint8)
    image[40:80, 60:110] = (20, 30, 220)  # the object fills half of the box below
    box = np.array([[45.0, 30.0, 125.0, 90.0]])
    mask = GrabCutSegmenter(crop_px=128).segment(image, box)[0]
    truth = np.zeros_like(mask)
    truth[40:80, 60:110] = True
    iou = (mask & truth).sum() / (mask | truth).sum()
    assert iou > 0.8 and not mask[:30].any()


def test_grabcut_masks_overlap_the_lidar_points_of_real_objects(nusc_log: Path, nusc_views: dict[str, CameraView]) -> None:
    with SceneLog(nusc_log) as log:
        frame = log.keyframe(0)
    fractions = []
    for cam in ("CAM_FRONT", "CAM_BACK"):
        view = nusc_views[cam]
        boxes, _, tracks = visible_gt(view, ("car", "pedestrian", "truck"))
        masks = erode_masks(GrabCutSegmenter(crop_px=256).segment(view.image, boxes), 1)
        inside_box = box_masks(boxes, *view.image.shape[:2])
        for mask, in_box, track in zip(masks, inside_box, tracks):
            px = object_pixels(frame, view, track)
            hit = mask[px[:, 1], px[:, 0]]
            fractions.append(hit.mean())
            # The mask is informative: object points are denser in it than in the rest of the box.
            assert hit.sum() / mask.sum() > (~hit).sum() / max(1, (in_box & ~mask).sum())
    # 2026-12: per object 0.41 (truck), 1.0, 1.0, 0.38, 0.93 (CAM_FRONT), 0.98, 1.0, 0.43, 1.0, 0.70 (CAM_BACK).
    assert len(fractions) == 10 and min(fractions) > 0.3 and np.mean(fractions) > 0.7


def test_grabcut_masks_do_not_depend_on_the_thread_count(nusc_views: dict[str, CameraView]) -> None:
    view = nusc_views["CAM_FRONT"]
    boxes, _, _ = visible_gt(view, ("car", "pedestrian", "truck", "barrier"))
    assert len(boxes) >= 4
    one = GrabCutSegmenter(crop_px=64, threads=1).segment(view.image, boxes)
    for threads in (2, 3):
        assert np.array_equal(GrabCutSegmenter(crop_px=64, threads=threads).segment(view.image, boxes), one)


def test_a_frame_without_detections_gives_an_empty_mask_table(tmp_path: Path) -> None:
    from cm3d_pipeline.labeling.segmenters import segment_keyframes
    from tests.tiny_logs import write_tiny_log

    with SceneLog(write_tiny_log(tmp_path / "t.mcap")) as log:
        out = segment_keyframes(log, {0: detections_table([], [], "coco-ssd")}, GrabCutSegmenter())
    assert out[0].num_rows == 0 and out[0].schema == MASK_SCHEMA


def test_inscribed_ellipse_on_the_box_window_equals_the_full_image_formula() -> None:
    from cm3d_pipeline.labeling.segmenters.grabcut import inscribed_ellipse

    rng = np.random.default_rng(0)
    ys, xs = np.ogrid[:150, :180]
    for _ in range(300):  # boxes inside, across the border and outside the image
        x1, y1 = rng.uniform(-150, 250, 2)
        box = np.array([x1, y1, x1 + rng.uniform(0, 120), y1 + rng.uniform(0, 90)])
        cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
        ax, ay = max((box[2] - box[0]) / 2, 0.5), max((box[3] - box[1]) / 2, 0.5)
        full = ((xs + 0.5 - cx) / ax) ** 2 + ((ys + 0.5 - cy) / ay) ** 2 <= 1.0
        assert np.array_equal(inscribed_ellipse(box, 150, 180), full)
