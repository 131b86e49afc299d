"""Seeded synthetic ground truth and noisy detections, for evaluation tests and benchmarks.

`synthetic_case(seed)` draws samples around random ego positions with every class, boxes beyond
the class ranges, boxes without points, pitch and roll in the quaternions, unknown velocities,
missing attributes, empty samples, samples with ground truth but no predictions, duplicates,
false positives, class confusions and (optionally) scores rounded so that they tie. The output
is the two JSON documents of `cm3d eval` plus the bike racks, so that every path (loader,
filters, protocol) can be exercised and compared with the devkit.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cm3d_pipeline.classes import CLASSES

# Mean [w, l, h] per class (METHOD.md section 2, dataset means); only to make sizes plausible.
_MEAN_WLH = {
    "car": (1.91, 4.62, 1.68), "truck": (2.38, 6.89, 2.60), "bus": (2.59, 11.47, 3.81),
    "trailer": (2.29, 10.20, 3.70), "construction_vehicle": (2.47, 5.5, 2.38),
    "pedestrian": (0.60, 0.73, 1.76), "motorcycle": (0.76, 1.95, 1.57), "bicycle": (0.63, 1.82, 1.39),
    "traffic_cone": (0.42, 0.43, 0.70), "barrier": (0.60, 2.32, 1.06),
}
_ATTRIBUTES = {
    "pedestrian": ("pedestrian.moving", "pedestrian.sitting_lying_down", "pedestrian.standing"),
    "bicycle": ("cycle.with_rider", "cycle.without_rider"),
    "motorcycle": ("cycle.with_rider", "cycle.without_rider"),
    **{c: ("vehicle.moving", "vehicle.parked", "vehicle.stopped")
       for c in ("car", "truck", "bus", "trailer", "construction_vehicle")},
}
_CLASS_WEIGHTS = np.array([0.35, 0.08, 0.03, 0.03, 0.03, 0.2, 0.04, 0.04, 0.1, 0.1])


@dataclass(frozen=True)
class SyntheticOptions:
    """Knobs of `synthetic_case`; the defaults give small, varied cases for tests."""

    num_samples: int = 20
    max_gt_per_sample: int = 25
    gt_per_sample: int | None = None  # exactly this many GT boxes in every sample (benchmarks)
    detect_prob: float = 0.75
    false_positive_rate: float = 0.3  # false positives per sample, as a fraction of its GT (min 1 draw)
    round_scores: bool = False  # round scores to 0.01, which creates ties (as the reference does)
    with_bike_racks: bool = True
    max_radius_m: float = 65.0


@dataclass(frozen=True)
class SyntheticCase:
    """Ground-truth and prediction documents (the `cm3d eval` formats) and bike racks.

    Attributes:
        gt_doc: Ground-truth JSON document.
        pred_doc: Prediction (results) JSON document, listing every sample.
        bike_racks: Sample token -> (K, 7) rack boxes [x, y, z, l, w, h, yaw], global frame.
    """

    gt_doc: dict[str, Any]
    pred_doc: dict[str, Any]
    bike_racks: dict[str, np.ndarray] = field(default_factory=dict)


def quaternion_from_euler(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(N, 4) scalar-first quaternions of intrinsic z-y'-x'' rotations (yaw, pitch, roll), radians."""
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    return np.column_stack([
        cy * cp * cr + sy * sp * sr,
        cy * cp * sr - sy * sp * cr,
        cy * sp * cr + sy * cp * sr,
        sy * cp * cr - cy * sp * sr,
    ])


def synthetic_case(seed: int, options: SyntheticOptions = SyntheticOptions()) -> SyntheticCase:
    """A seeded random evaluation case (see the module docstring)."""
    rng = np.random.default_rng(seed)
    gt_results: dict[str, list] = {}
    pred_results: dict[str, list] = {}
    egos: dict[str, list[float]] = {}
    racks: dict[str, np.ndarray] = {}
    for s in range(options.num_samples):
        token = f"sample-{seed}-{s:04d}"
        ego = np.array([rng.uniform(300, 2000), rng.uniform(300, 2000), rng.uniform(0, 2)])
        egos[token] = ego.tolist()
        if options.gt_per_sample is not None:
            n_gt, keep_pred = options.gt_per_sample, True
        else:  # every 7th sample has no GT, every 11th (from the 6th) no predictions
            n_gt, keep_pred = (int(rng.integers(0, options.max_gt_per_sample + 1)) if s % 7 else 0), s % 11 != 5
        gt = _ground_truth(rng, ego, n_gt, options.max_radius_m)
        pred = _predictions(rng, gt, ego, options) if keep_pred else _empty_boxes()
        gt_results[token] = _records(gt, token, ego=ego)
        pred_results[token] = _records(pred, token)
        if options.with_bike_racks:
            racks_s = _bike_racks(rng, gt)
            if len(racks_s):
                racks[token] = racks_s
    gt_doc = {"results": gt_results, "ego_translation": egos, "meta": {}}
    pred_doc = {"results": pred_results, "meta": {"use_lidar": True}}
    return SyntheticCase(gt_doc, pred_doc, racks)


def _empty_boxes() -> dict[str, np.ndarray]:
    return _ground_truth(np.random.default_rng(0), np.zeros(3), 0, 1.0)


def _ground_truth(rng: np.random.Generator, ego: np.ndarray, n: int, max_radius: float) -> dict[str, np.ndarray]:
    names = rng.choice(np.array(CLASSES), size=n, p=_CLASS_WEIGHTS / _CLASS_WEIGHTS.sum())
    radius = rng.uniform(1, max_radius, n)
    bearing = rng.uniform(-np.pi, np.pi, n)
    xyz = ego + np.column_stack([radius * np.cos(bearing), radius * np.sin(bearing), rng.normal(0, 0.5, n)])
    mean = np.array([_MEAN_WLH[c] for c in names]).reshape(n, 3)
    wlh = mean * rng.uniform(0.8, 1.25, (n, 3))
    yaw, pitch, roll = rng.uniform(-np.pi, np.pi, n), rng.normal(0, 0.05, n), rng.normal(0, 0.05, n)
    vel = rng.normal(0, 3, (n, 2)) * np.isin(names, ["traffic_cone", "barrier"], invert=True)[:, None]
    vel[rng.random(n) < 0.05] = np.nan
    attrs = np.array([_pick_attribute(rng, c) for c in names], dtype=object)
    attrs[rng.random(n) < 0.03] = ""
    num_pts = np.where(rng.random(n) < 0.1, 0, rng.integers(1, 500, n))
    num_pts[rng.random(n) < 0.05] = -1
    return {"name": names, "xyz": xyz, "wlh": wlh, "yaw": yaw, "pitch": pitch, "roll": roll,
            "vel": vel, "attr": attrs, "score": np.full(n, -1.0), "num_pts": num_pts}


def _predictions(rng: np.random.Generator, gt: dict[str, np.ndarray], ego: np.ndarray,
                 options: SyntheticOptions) -> dict[str, np.ndarray]:
    n_gt = len(gt["name"])
    hit = rng.random(n_gt) < options.detect_prob
    src = np.concatenate([np.flatnonzero(hit), rng.choice(n_gt, size=int(0.1 * n_gt)) if n_gt else []]).astype(int)
    det = {k: v[src].copy() for k, v in gt.items()}
    k = len(src)
    sigma = rng.choice([0.1, 0.4, 0.9, 1.8], size=k)[:, None]
    det["xyz"] += rng.normal(0, 1, (k, 3)) * sigma
    det["wlh"] *= rng.uniform(0.7, 1.4, (k, 3))
    det["yaw"] += rng.normal(0, 0.2, k) + np.pi * (rng.random(k) < 0.1)
    det["vel"] = np.nan_to_num(det["vel"]) + rng.normal(0, 1, (k, 2))
    swap = rng.random(k) < 0.1
    det["name"][swap] = rng.choice(np.array(CLASSES), size=int(swap.sum()))
    det["attr"] = np.array([_pick_attribute(rng, c) if rng.random() < 0.3 or a == "" else a
                            for c, a in zip(det["name"], det["attr"])], dtype=object)
    det["score"] = np.clip(1.0 / (1.0 + sigma[:, 0]) + rng.normal(0, 0.15, k), 0.01, 1.0)
    n_fp = int(rng.integers(0, max(1, int(options.false_positive_rate * n_gt)) + 1))
    fp = _ground_truth(rng, ego, n_fp, options.max_radius_m)
    fp["score"] = rng.uniform(0.01, 0.7, n_fp)
    fp["attr"] = np.array([_pick_attribute(rng, c) for c in fp["name"]], dtype=object)
    fp["vel"] = rng.normal(0, 2, (n_fp, 2))
    out = {key: np.concatenate([det[key], fp[key]]) for key in det}
    out["num_pts"] = np.full(len(out["name"]), -1)
    if options.round_scores:
        out["score"] = np.round(out["score"], 2)
    order = rng.permutation(len(out["name"]))
    return {key: value[order] for key, value in out.items()}


def _pick_attribute(rng: np.random.Generator, name: str) -> str:
    options = _ATTRIBUTES.get(str(name), ())
    return str(options[rng.integers(len(options))]) if options else ""


def _bike_racks(rng: np.random.Generator, gt: dict[str, np.ndarray]) -> np.ndarray:
    """A rack around some bicycles/motorcycles of the sample (so both sides lose boxes)."""
    cycles = np.flatnonzero(np.isin(gt["name"], ["bicycle", "motorcycle"]))
    chosen = cycles[rng.random(len(cycles)) < 0.5]
    if not len(chosen):
        return np.zeros((0, 7))
    centre = gt["xyz"][chosen] + rng.normal(0, 0.3, (len(chosen), 3))
    lwh = rng.uniform(2.0, 6.0, (len(chosen), 3))
    return np.column_stack([centre, lwh, rng.uniform(-np.pi, np.pi, len(chosen))])


def _records(boxes: dict[str, np.ndarray], token: str, *, ego: np.ndarray | None = None) -> list[dict[str, Any]]:
    quats = quaternion_from_euler(boxes["yaw"], boxes["pitch"], boxes["roll"]).tolist()
    out = []
    for i in range(len(boxes["name"])):
        vel = [None if np.isnan(v) else float(v) for v in boxes["vel"][i]]
        record = {
            "sample_token": token, "translation": boxes["xyz"][i].tolist(), "size": boxes["wlh"][i].tolist(),
            "rotation": quats[i], "velocity": vel, "detection_name": str(boxes["name"][i]),
            "detection_score": float(boxes["score"][i]), "attribute_name": str(boxes["attr"][i]),
        }
        if ego is not None:
            record["num_pts"] = int(boxes["num_pts"][i])
            record["ego_translation"] = ego.tolist()
        out.append(record)
    return out
