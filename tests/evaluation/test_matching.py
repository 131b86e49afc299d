"""Parallel greedy matching equals the serial loop; candidate search and tie order."""

from __future__ import annotations

import numpy as np
import pytest

from cm3d_pipeline.evaluation.matching import (
    greedy_match,
    neighbour_pairs,
    ranks_from_order,
    score_order,
    xy_distance,
)


def _serial(pred_rank, pair_pred, pair_gt, pair_cost, n_gt):
    """The devkit's loop: in rank order, take the cheapest free candidate (first on ties)."""
    match = np.full(len(pred_rank), -1)
    taken = set()
    for p in np.argsort(pred_rank):
        best, best_cost = -1, np.inf
        for k in np.flatnonzero(pair_pred == p)[np.argsort(pair_gt[pair_pred == p], kind="stable")]:
            g = pair_gt[k]
            if g not in taken and pair_cost[k] < best_cost:
                best, best_cost = g, pair_cost[k]
        if best >= 0:
            taken.add(best)
            match[p] = best
    return match


@pytest.mark.parametrize("seed", range(20))
def test_greedy_match_equals_serial_loop(seed):
    rng = np.random.default_rng(seed)
    n_pred, n_gt = int(rng.integers(1, 80)), int(rng.integers(1, 60))
    k = int(rng.integers(0, 4 * n_pred))
    pairs = np.unique(np.column_stack([rng.integers(0, n_pred, k), rng.integers(0, n_gt, k)]), axis=0)
    cost = np.round(rng.uniform(0, 2, len(pairs)), 1)  # many equal costs: the tie rule matters
    rank = rng.permutation(n_pred)
    ours = greedy_match(rank, pairs[:, 0], pairs[:, 1], cost, n_gt)
    np.testing.assert_array_equal(ours, _serial(rank, pairs[:, 0], pairs[:, 1], cost, n_gt))


def test_greedy_match_chain_of_conflicts():
    # p0 takes g0; p1 then wants g0 but falls back to g1; p2 wants g1 and falls back to g2.
    pair_pred = np.array([0, 1, 1, 2, 2])
    pair_gt = np.array([0, 0, 1, 1, 2])
    cost = np.array([0.1, 0.1, 0.2, 0.1, 0.2])
    np.testing.assert_array_equal(greedy_match(np.arange(3), pair_pred, pair_gt, cost, 3), [0, 1, 2])


def test_greedy_match_without_pairs():
    assert greedy_match(np.arange(3), np.zeros(0, int), np.zeros(0, int), np.zeros(0), 5).tolist() == [-1, -1, -1]


def test_score_order_is_the_devkit_sort():
    rng = np.random.default_rng(0)
    scores = np.round(rng.random(300), 1)
    expected = [i for (v, i) in sorted((v, i) for (i, v) in enumerate(scores.tolist()))][::-1]
    assert score_order(scores).tolist() == expected
    order = score_order(scores)
    assert ranks_from_order(order)[order].tolist() == list(range(300))


def test_neighbour_pairs_equals_brute_force():
    rng = np.random.default_rng(1)
    pred_xy, gt_xy = rng.uniform(0, 30, (300, 2)), rng.uniform(0, 30, (200, 2))
    pred_group, gt_group = rng.integers(-1, 4, 300), rng.integers(0, 4, 200)
    pi, gi = neighbour_pairs(pred_xy, pred_group, gt_xy, gt_group, 4.0)
    d = np.linalg.norm(pred_xy[:, None] - gt_xy[None], axis=-1)
    want = {(int(i), int(j)) for i, j in zip(*np.nonzero((d <= 4.0) & (pred_group[:, None] == gt_group[None])))}
    got = {(int(i), int(j)) for i, j in zip(pi, gi)}
    assert want <= got
    assert all(d[i, j] <= 4.0 + 1e-5 and pred_group[i] == gt_group[j] for i, j in got)


def test_xy_distance_rounds_like_numpy_norm():
    rng = np.random.default_rng(2)
    a, b = rng.normal(size=(2000, 2)) * 50, rng.normal(size=(2000, 2)) * 50
    expected = np.array([np.linalg.norm(y - x) for x, y in zip(a, b)])
    assert np.array_equal(xy_distance(a, b), expected)
