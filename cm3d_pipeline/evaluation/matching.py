"""Greedy matching of predictions to ground truth in score order, exact and vectorised.

The devkit walks the predictions of a class in descending score and gives each the best
(nearest) ground-truth box of its sample that no earlier prediction took, if it is close enough.
That loop is sequential, but only within a sample: predictions of different samples (or
classes) never compete. `greedy_match` resolves all of them together in a few rounds of array
operations with exactly the serial result:

- Only candidate pairs can match (same sample and class, within the threshold). A box that is
  not a candidate can never be the nearest box under the threshold, so dropping it first is exact.
- In each round every unresolved prediction proposes its best still-free candidate. A proposal
  is final when no unresolved prediction ranked earlier has that ground-truth box among its own
  free candidates: nothing earlier can take it any more, and the proposer's better candidates
  are already gone. Predictions left without free candidates are final false positives.
- The earliest unresolved prediction always wins, so every round makes progress; in practice a
  handful of rounds suffice because conflicts only chain through overlapping candidates.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def score_order(scores: NDArray[np.float64]) -> NDArray[np.int64]:
    """Row indices by descending score; among equal scores the later row comes first.

    This is the devkit's `sorted((v, i) for (i, v) in enumerate(confs))[::-1]`.
    """
    n = len(scores)
    return np.lexsort((np.arange(n), np.asarray(scores, dtype=np.float64)))[::-1].astype(np.int64)


def ranks_from_order(order: NDArray[np.int64]) -> NDArray[np.int64]:
    """Inverse permutation: rank[row] = position of the row in `order`."""
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order), dtype=np.int64)
    return rank


def neighbour_pairs(
    pred_xy: NDArray[np.float64],
    pred_group: NDArray[np.int64],
    gt_xy: NDArray[np.float64],
    gt_group: NDArray[np.int64],
    radius: float,
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """All (prediction, ground truth) pairs of the same group with xy distance <= radius.

    A superset query: callers recompute the exact distance and apply their own strict test.
    Groups (e.g. sample x class) are kept apart by stacking them along a third axis spaced
    more than `radius` apart, so one KD-tree query serves every group.

    Args:
        pred_xy: (P, 2) prediction centres, metres.
        pred_group: (P,) group id of each prediction; negative ids never match.
        gt_xy: (G, 2) ground-truth centres, metres.
        gt_group: (G,) group id of each ground-truth box.
        radius: Search radius, metres.

    Returns:
        (pred_index, gt_index), int64 arrays of equal length, in no particular order.
    """
    empty = np.zeros(0, dtype=np.int64)
    pred_rows = np.flatnonzero(pred_group >= 0)
    if not len(pred_rows) or not len(gt_xy):
        return empty, empty
    spacing = 2.0 * radius + 1.0
    pred_pts = np.column_stack([pred_xy[pred_rows], pred_group[pred_rows] * spacing])
    gt_pts = np.column_stack([gt_xy, gt_group * spacing])
    margin = radius * (1 + 1e-9) + 1e-6  # the tree's own rounding must not lose a pair
    from scipy.spatial import cKDTree  # here: scipy.spatial is ~0.25 s of the code location's load

    pairs = cKDTree(pred_pts).sparse_distance_matrix(cKDTree(gt_pts), margin, output_type="ndarray")
    pred_index = pred_rows[pairs["i"].astype(np.int64)]
    gt_index = pairs["j"].astype(np.int64)
    same = pred_group[pred_index] == gt_group[gt_index]
    return pred_index[same], gt_index[same]


def xy_distance(a_xy: NDArray[np.float64], b_xy: NDArray[np.float64]) -> NDArray[np.float64]:
    """Row-wise xy distance, computed like `np.linalg.norm` of the 2-vector (same rounding)."""
    d = np.asarray(b_xy, dtype=np.float64) - np.asarray(a_xy, dtype=np.float64)
    return np.sqrt(np.vecdot(d, d))


def greedy_match(
    pred_rank: NDArray[np.int64],
    pair_pred: NDArray[np.int64],
    pair_gt: NDArray[np.int64],
    pair_cost: NDArray[np.float64],
    n_gt: int,
) -> NDArray[np.int64]:
    """Serial greedy assignment in rank order, computed in parallel rounds.

    Args:
        pred_rank: (P,) unique priority of each prediction, 0 = first served.
        pair_pred: (K,) prediction of each candidate pair.
        pair_gt: (K,) ground-truth box of each candidate pair, 0 <= id < n_gt.
        pair_cost: (K,) preference, lower is better (distance, or -IoU); ties go to the lower
            ground-truth id, like the devkit's first-minimum rule.
        n_gt: Number of ground-truth ids.

    Returns:
        (P,) matched ground-truth id of each prediction, -1 for none.
    """
    match = np.full(len(pred_rank), -1, dtype=np.int64)
    if not len(pair_pred):
        return match
    rank = pred_rank[pair_pred]
    order = np.lexsort((pair_gt, pair_cost, rank))
    pp, pg, pr = pair_pred[order], pair_gt[order], rank[order]
    big = np.iinfo(np.int64).max
    first_claim = np.full(n_gt, big, dtype=np.int64)
    resolved = np.zeros(len(pred_rank), dtype=bool)
    taken = np.zeros(n_gt, dtype=bool)
    while len(pp):
        proposal = np.ones(len(pp), dtype=bool)
        proposal[1:] = pp[1:] != pp[:-1]  # pairs are grouped by prediction, best first
        np.minimum.at(first_claim, pg, pr)
        win = proposal & (first_claim[pg] == pr)
        match[pp[win]] = pg[win]
        taken[pg[win]] = True
        resolved[pp[win]] = True
        first_claim[pg] = big
        keep = ~resolved[pp] & ~taken[pg]
        pp, pg, pr = pp[keep], pg[keep], pr[keep]
    return match
