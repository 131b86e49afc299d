"""Pillarisation, the pillar encoder, the BEV scatter and the losses, on tiny hand-built tensors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cm3d_pipeline.training.config import GridConfig
from cm3d_pipeline.training.losses import centerpoint_loss, focal_loss_sum
from cm3d_pipeline.training.model import build_centerpoint
from cm3d_pipeline.training.pillars import PillarFeatureNet, Pillarizer, scatter_to_bev
from cm3d_pipeline.training.targets import TaskTargets, assign_targets
from tests.training._data import perfect_output, reference_pillar_groups, tiny

GRID = GridConfig(point_range_m=(-4.0, -4.0, -2.0, 4.0, 4.0, 2.0), pillar_size_m=(1.0, 1.0), max_points_per_pillar=3,
                  max_pillars_train=100, max_pillars_test=100)


def _points(rng: np.random.Generator, n: int) -> torch.Tensor:
    pts = np.column_stack([rng.uniform(-5, 5, (n, 2)), rng.uniform(-3, 3, n), rng.uniform(0, 1, n), rng.uniform(0, 0.2, n)])
    return torch.from_numpy(pts.astype(np.float32))


def test_pillars_match_the_plain_grouping() -> None:
    rng = np.random.default_rng(0)
    points = _points(rng, 400)
    batch = torch.from_numpy(rng.integers(0, 2, 400))
    pillars = Pillarizer(GRID).train()(points, batch, 2)
    expected = reference_pillar_groups(points.numpy(), batch.numpy(), GRID)
    nx, ny = GRID.grid_shape
    got: dict[tuple[int, int, int], list[tuple]] = {}
    for p, idx in zip(pillars.points.numpy(), pillars.pillar_of_point.numpy()):
        key = int(pillars.pillar_keys[idx])
        got.setdefault((key // (nx * ny), (key % (nx * ny)) // nx, key % nx), []).append(tuple(p))
    assert set(got) == set(expected)
    for key, rows in expected.items():
        assert sorted(got[key]) == sorted(tuple(points[i].numpy()) for i in rows)


def test_max_pillars_keeps_the_densest_per_frame() -> None:
    grid = GridConfig(point_range_m=GRID.point_range_m, pillar_size_m=(1.0, 1.0), max_points_per_pillar=10,
                      max_pillars_train=2, max_pillars_test=2)
    # frame 0: 3 points in cell A, 2 in B, 1 in C; frame 1: one point
    xy = [(0.5, 0.5)] * 3 + [(1.5, 0.5)] * 2 + [(2.5, 0.5)] + [(0.5, 0.5)]
    points = torch.tensor([[x, y, 0.0, 0.5, 0.0] for x, y in xy])
    batch = torch.tensor([0, 0, 0, 0, 0, 0, 1])
    pillars = Pillarizer(grid).eval()(points, batch, 2)
    assert pillars.num_pillars == 3 and len(pillars.points) == 6
    counts = torch.bincount(pillars.pillar_of_point).tolist()
    assert sorted(counts) == [1, 2, 3]


def test_pillar_feature_is_the_maximum_over_its_own_points() -> None:
    rng = np.random.default_rng(1)
    points = _points(rng, 300)
    batch = torch.zeros(300, dtype=torch.long)
    pillarizer, encoder = Pillarizer(GRID).eval(), PillarFeatureNet((8,), GRID).eval()
    pillars = pillarizer(points, batch, 1)
    features = encoder(pillars)
    per_point = torch.relu(encoder.layers[0]["norm"](encoder.layers[0]["linear"](encoder.point_features(pillars))))
    for p in range(pillars.num_pillars):
        assert torch.allclose(features[p], per_point[pillars.pillar_of_point == p].max(dim=0).values)
    canvas = scatter_to_bev(features, pillars.pillar_keys, 1, GRID)
    nx, _ = GRID.grid_shape
    key = int(pillars.pillar_keys[0])
    assert torch.equal(canvas[0, :, key // nx, key % nx], features[0])
    assert int((canvas.abs().sum(1) > 0).sum()) <= pillars.num_pillars


def test_model_accepts_an_empty_frame_in_the_batch() -> None:
    config = tiny()
    model = build_centerpoint(config, seed=0).eval()
    points = _points(np.random.default_rng(2), 500)
    out = model(points, torch.zeros(500, dtype=torch.long), 2)  # frame 1 has no points
    assert out.tasks[0].heatmap.shape == (2, 1, *config.head_shape)
    assert all(torch.isfinite(t.heatmap).all() for t in out.tasks)


def test_focal_loss_is_small_for_a_perfect_heatmap_and_counts_positives() -> None:
    config = tiny()
    boxes = torch.tensor([[5.0, 5.0, 0, 4, 2, 1.5, 0, 0, 0], [-5.0, 5.0, 0, 4, 2, 1.5, 0, 0, 0]])
    t = assign_targets(boxes, torch.zeros(2, dtype=torch.long), config)[0]
    good = torch.logit(t.heatmap.clamp(1e-6, 1 - 1e-6))[None]
    loss_good, pos = focal_loss_sum(good, t.heatmap[None])
    loss_bad, _ = focal_loss_sum(torch.zeros_like(good), t.heatmap[None])
    assert pos == 2
    assert loss_good < 1.0 < 1000 < loss_bad  # p = 0.5 on 128 x 128 negatives costs ~2800


def _batch(config, frames):
    per_frame = [assign_targets(b, lab, config) for b, lab in frames]
    return [TaskTargets.stack([f[t] for f in per_frame]) for t in range(len(per_frame[0]))]


def test_split_batches_with_global_counts_sum_to_the_full_batch_loss() -> None:
    """Two processes each normalising by the global counts add up to one process's loss."""
    config = tiny()
    gen = torch.Generator().manual_seed(0)
    frames = [(torch.tensor([[5.0, 5.0, 0, 4, 2, 1.5, 0, 0, 0], [1.0, -3.0, 0, 0.7, 0.6, 1.7, 0, 0, 0]]), torch.tensor([0, 8])),
              (torch.tensor([[-8.0, 2.0, 0, 4, 2, 1.5, 0, 0, 0]]), torch.tensor([0]))]
    H, W = config.head_shape
    output = perfect_output(assign_targets(*frames[0], config), config)
    for t in output.tasks:  # two frames of random predictions
        t.heatmap = torch.randn((2, *t.heatmap.shape[1:]), generator=gen)
        t.box = torch.randn((2, *t.box.shape[1:]), generator=gen)
    full = centerpoint_loss(output, _batch(config, frames), config.loss)
    halves = []
    for i in range(2):
        part = perfect_output(assign_targets(*frames[i], config), config)
        for t, src in zip(part.tasks, output.tasks):
            t.heatmap, t.box = src.heatmap[i:i + 1], src.box[i:i + 1]
        other = _batch(config, [frames[1 - i]])

        def reducer(counts, other=other, part=part):  # this process's counts + the other process's
            extra = torch.stack([torch.stack([(o.heatmap == 1).sum().float(), o.mask.sum().float()]) for o in other])
            return counts + extra
        halves.append(centerpoint_loss(part, _batch(config, [frames[i]]), config.loss, count_reducer=reducer))
    for name in full:
        assert float(halves[0][name] + halves[1][name]) == pytest.approx(float(full[name]), rel=1e-5)
