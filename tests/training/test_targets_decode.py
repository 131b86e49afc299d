"""Targets and decoding: Gaussian heatmaps, box codes, and the round trip back to boxes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cm3d_pipeline.training.decode import decode_detections
from cm3d_pipeline.training.targets import assign_targets, draw_heatmap, gaussian_radius
from tests.training._data import perfect_output, tiny

# x, y, z, length, width, height, yaw, vx, vy (keyframe LiDAR frame); one per task group and more
HAND_MADE = np.array([
    [10.3, -5.2, -0.8, 4.5, 1.8, 1.5, 0.3, 2.0, 0.5],      # car
    [-20.1, 30.7, -1.0, 0.7, 0.6, 1.7, -2.0, 0.0, 0.0],    # pedestrian
    [40.0, 40.0, 0.0, 12.0, 2.5, 4.0, 3.1, -5.0, 1.0],     # bus, yaw near pi
    [3.0, 3.0, -1.0, 0.3, 0.3, 0.7, 0.0, 0.0, 0.0],        # traffic cone
    [-50.9, -50.9, 0.2, 8.0, 2.6, 3.6, -3.1, 0.0, 0.0],    # truck in the grid's first cell
    [0.01, -0.01, 0.5, 0.5, 1.2, 0.9, 1.57, 0.0, 0.0],     # barrier at the origin
], dtype=np.float32)
HAND_CLASSES = ["car", "pedestrian", "bus", "traffic_cone", "truck", "barrier"]


def _labels(config, names):
    return torch.tensor([config.classes.index(n) for n in names])


def test_gaussian_radius_known_values() -> None:
    # CornerNet's three cases at min_overlap 0.1; the third is the smallest for these boxes
    r = gaussian_radius(torch.tensor([4.5 / 0.8, 0.7 / 0.8, 12 / 0.8]), torch.tensor([1.8 / 0.8, 0.6 / 0.8, 2.5 / 0.8]), 0.1)
    assert r.tolist() == pytest.approx([1.48767, 0.35, 2.67751], abs=1e-4)


def test_heatmap_peaks_are_one_at_centre_cells_and_radius_floor_holds() -> None:
    config = tiny()
    targets = assign_targets(torch.from_numpy(HAND_MADE), _labels(config, HAND_CLASSES), config)
    H, W = config.head_shape
    cell = config.head_cell_m[0]
    for box, name in zip(HAND_MADE, HAND_CLASSES):
        task = next(i for i, g in enumerate(config.data.task_groups) if name in g)
        channel = config.data.task_groups[task].index(name)
        col, row = int((box[0] + 51.2) // cell), int((box[1] + 51.2) // cell)
        heat = targets[task].heatmap[channel]
        assert heat[row, col] == 1.0
        # radius >= 2 cells: the Gaussian is non-zero two cells away, zero three cells away
        if 3 <= row < H - 3:
            assert heat[row + 2, col] > 0 and heat[row + 3, col] == 0
    total_peaks = sum(int((t.heatmap == 1).sum()) for t in targets)
    assert total_peaks == len(HAND_MADE)


def test_overlapping_gaussians_combine_by_maximum() -> None:
    cells = torch.tensor([[10, 10], [11, 10]])
    heat = draw_heatmap(cells, torch.tensor([2, 2]), torch.tensor([0, 0]), 1, 32, 32)[0]
    single = draw_heatmap(cells[:1], torch.tensor([2]), torch.tensor([0]), 1, 32, 32)[0]
    assert heat[10, 10] == 1 and heat[10, 11] == 1
    assert torch.all(heat >= single)
    assert heat[10, 12] == pytest.approx(math.exp(-1 / (2 * (5 / 6) ** 2)), abs=1e-6)


def test_round_trip_recovers_hand_made_boxes_exactly() -> None:
    config = tiny()
    labels = _labels(config, HAND_CLASSES)
    targets = assign_targets(torch.from_numpy(HAND_MADE), labels, config)
    det = decode_detections(perfect_output(targets, config), config)[0]
    assert len(det) == len(HAND_MADE)
    for box, label in zip(HAND_MADE, labels.tolist()):
        j = int(np.argmin(np.linalg.norm(det.boxes[:, :2] - box[:2], axis=1)))
        assert det.labels[j] == label
        assert np.allclose(det.boxes[j, [0, 1, 2, 3, 4, 5, 7, 8]], box[[0, 1, 2, 3, 4, 5, 7, 8]], atol=1e-4)
        dyaw = math.atan2(math.sin(det.boxes[j, 6] - box[6]), math.cos(det.boxes[j, 6] - box[6]))
        assert abs(dyaw) < 1e-5
        assert det.scores[j] == pytest.approx(1.0, abs=1e-5)


def test_boxes_outside_the_grid_are_not_targets_and_the_nearest_are_kept() -> None:
    config = tiny(**{"targets.max_objects": 2})
    boxes = torch.tensor([[60.0, 0, 0, 4, 2, 1.5, 0, 0, 0], [30.0, 0, 0, 4, 2, 1.5, 0, 0, 0],
                          [5.0, 0, 0, 4, 2, 1.5, 0, 0, 0], [-10.0, 0, 0, 4, 2, 1.5, 0, 0, 0]])
    targets = assign_targets(boxes, torch.zeros(4, dtype=torch.long), config)
    car = targets[0]
    assert int(car.mask.sum()) == 2
    kept_x = (car.index[car.mask] % config.head_shape[1]).float() * 0.8 - 51.2
    assert sorted(kept_x.tolist()) == pytest.approx([-10.4, 4.8], abs=1e-4)  # the cells of x = -10 and x = 5
    assert int((car.heatmap == 1).sum()) == 2


def test_nan_velocity_becomes_zero_target() -> None:
    config = tiny()
    boxes = torch.tensor([[5.0, 5.0, 0, 4, 2, 1.5, 0.2, float("nan"), float("nan")]])
    car = assign_targets(boxes, torch.zeros(1, dtype=torch.long), config)[0]
    assert torch.isfinite(car.box).all() and car.box[0, 6:8].tolist() == [0.0, 0.0]


def test_decode_caps_boxes_and_applies_threshold() -> None:
    config = tiny(**{"decode.post_max_boxes": 3, "decode.peak_max_pool": False})
    H, W = config.head_shape
    rng = torch.Generator().manual_seed(0)
    # random logits around the threshold: many cells pass, the cap keeps the 3 best
    out = perfect_output(assign_targets(torch.zeros(0, 9), torch.zeros(0, dtype=torch.long), config), config)
    for t in out.tasks:
        t.heatmap = torch.randn(t.heatmap.shape, generator=rng) - 1.0
    det = decode_detections(out, config)[0]
    assert len(det) == 3 and np.all(np.diff(det.scores) <= 0) and np.all(det.scores > 0.1)
    empty = tiny()
    det = decode_detections(perfect_output(assign_targets(torch.zeros(0, 9), torch.zeros(0, dtype=torch.long), empty), empty), empty)[0]
    assert len(det) == 0 and det.boxes.shape == (0, 9)
