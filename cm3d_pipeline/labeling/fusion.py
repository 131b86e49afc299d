"""Late fusion of CM3D boxes with class-agnostic LiDAR-only boxes (METHOD.md section 2, Late fusion).

Boxes are matched one-to-one by rotated BEV IoU (Hungarian, IoU >= 0.2). LiDAR-only scores
are first mapped to CM3D's scale by a `ScoreCalibration` fitted on a held-out labeled split
(never the evaluation labels) and stored as a versioned JSON artifact. For a matched pair the
geometry (centre, size, heading) comes from the more confident box after calibration; class,
score and attribute stay CM3D's. Unmatched CM3D boxes are kept unchanged; unmatched LiDAR-only
boxes are kept as proposals for objects the cameras missed, classed by shape
(labeling/proposals.py), unless `keep_unmatched_lidar` is off (the paper drops them). A frame without camera images has no CM3D boxes
to fuse: `lidar_only_labels` makes its LiDAR-only boxes its labels (class-agnostic "object").
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from cm3d_pipeline.atomic import atomic_write_json
from cm3d_pipeline.boxes import with_columns
from cm3d_pipeline.errors import Cm3dError
from cm3d_pipeline.evaluation.iou import bev_iou_matrix
from cm3d_pipeline.geometry import wrap_angle
from cm3d_pipeline.labeling.config import BY_SHAPE, CalibrationMethod, FusionConfig
from cm3d_pipeline.labeling.priors import ShapePriors, load_shape_priors
from cm3d_pipeline.labeling.proposals import proposals_from_lidar

CALIBRATION_FORMAT = "cm3d.score_calibration"
CALIBRATION_VERSION = 1
_EPS = 1e-6


class CalibrationError(Cm3dError):
    """A score-calibration artifact is missing, malformed, or of another version."""

    def __init__(self, where: str, problem: str) -> None:
        super().__init__(f"score calibration {where}: {problem}")


@dataclass(frozen=True)
class ScoreCalibration:
    """Map LiDAR-only scores to CM3D's scale.

    Attributes:
        method: "temperature": sigmoid(logit(s) / parameter); "linear": clip(parameter * s, 0, 1).
        parameter: tau or alpha; (temperature, 1.0) is the identity.
        fitted_on: names of the held-out scenes it was fitted on (empty: not fitted).
        num_samples: boxes used in the fit.
        loss: mean binary cross-entropy on the fit set.
    """

    method: CalibrationMethod = "temperature"
    parameter: float = 1.0
    fitted_on: tuple[str, ...] = ()
    num_samples: int = 0
    loss: float = float("nan")

    def apply(self, scores: NDArray) -> NDArray:
        """(N,) calibrated scores in [0, 1]."""
        s = np.clip(np.asarray(scores, dtype=np.float64), _EPS, 1 - _EPS)
        if self.method == "linear":
            return np.clip(self.parameter * s, 0.0, 1.0)
        logit = np.log(s) - np.log1p(-s)
        return 1.0 / (1.0 + np.exp(-logit / self.parameter))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["fitted_on"] = list(self.fitted_on)
        d["loss"] = None if np.isnan(self.loss) else self.loss
        return {"format": CALIBRATION_FORMAT, "version": CALIBRATION_VERSION, **d}


def save_calibration(calibration: ScoreCalibration, path: str | Path) -> Path:
    """Write the artifact atomically (JSON with format and version)."""
    return atomic_write_json(path, calibration.to_dict())


def load_calibration(path: str | Path) -> ScoreCalibration:
    """Read an artifact written by save_calibration.

    Raises:
        CalibrationError: missing file, wrong format or version, bad parameter.
    """
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise CalibrationError(str(path), f"cannot be read ({exc})") from exc
    if doc.get("format") != CALIBRATION_FORMAT or doc.get("version") != CALIBRATION_VERSION:
        raise CalibrationError(str(path), f"format/version {doc.get('format')}/{doc.get('version')}, "
                                          f"expected {CALIBRATION_FORMAT}/{CALIBRATION_VERSION}")
    if doc.get("method") not in ("temperature", "linear") or not float(doc.get("parameter", 0)) > 0:
        raise CalibrationError(str(path), f"bad method/parameter {doc.get('method')}/{doc.get('parameter')}")
    loss = doc.get("loss")
    return ScoreCalibration(doc["method"], float(doc["parameter"]), tuple(doc.get("fitted_on", ())),
                            int(doc.get("num_samples", 0)), float("nan") if loss is None else float(loss))


def fit_calibration(scores: NDArray, is_true_positive: NDArray, *, method: CalibrationMethod = "temperature",
                    fitted_on: tuple[str, ...] = ()) -> ScoreCalibration:
    """Grid-search the parameter minimising binary cross-entropy of calibrated score vs TP label.

    The grid: alpha in 0.04 steps up to 4 (the reference's linear factor), or tau log-spaced in
    [0.05, 20]. Labels come from a held-out labeled split (see `true_positive_labels`).

    Raises:
        CalibrationError: no samples, or scores and labels of different lengths.
    """
    s = np.asarray(scores, dtype=np.float64)
    y = np.asarray(is_true_positive, dtype=np.float64)
    if len(s) == 0 or len(s) != len(y):
        raise CalibrationError("fit", f"need equal-length non-empty scores and labels, got {len(s)} and {len(y)}")
    grid = np.arange(1, 101) * 0.04 if method == "linear" else np.geomspace(0.05, 20.0, 121)
    best = (np.inf, 1.0)
    for p in grid:  # one step per grid value
        c = np.clip(ScoreCalibration(method, float(p)).apply(s), _EPS, 1 - _EPS)
        loss = float(-np.mean(y * np.log(c) + (1 - y) * np.log(1 - c)))
        best = min(best, (loss, float(p)))
    return ScoreCalibration(method, best[1], tuple(fitted_on), len(s), best[0])


def true_positive_labels(boxes: pa.Table, ground_truth: pa.Table, *, max_distance_m: float = 2.0) -> NDArray:
    """(N,) bool: greedy class-agnostic match by BEV centre distance (descending score, strict <)."""
    n = boxes.num_rows
    out = np.zeros(n, dtype=bool)
    if n == 0 or ground_truth.num_rows == 0:
        return out
    a = np.stack([boxes.column("x").to_numpy(), boxes.column("y").to_numpy()], 1)
    b = np.stack([ground_truth.column("x").to_numpy(), ground_truth.column("y").to_numpy()], 1)
    d = np.linalg.norm(a[:, None] - b[None], axis=2)
    taken = np.zeros(len(b), dtype=bool)
    for i in np.argsort(-boxes.column("score").to_numpy(), kind="stable"):  # one step per box
        dist = np.where(taken, np.inf, d[i])
        j = int(np.argmin(dist))
        if dist[j] < max_distance_m:
            taken[j] = out[i] = True
    return out


def match_bev(boxes_a: pa.Table, boxes_b: pa.Table, min_iou: float) -> tuple[NDArray, NDArray]:
    """Hungarian one-to-one matching on rotated BEV IoU; pairs (K, 2) rows of a and b, IoUs (K,)."""
    if boxes_a.num_rows == 0 or boxes_b.num_rows == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0)
    from scipy.optimize import linear_sum_assignment  # here: scipy.optimize is 0.6 s of the code location's load

    iou = bev_iou_matrix(_bev(boxes_a), _bev(boxes_b))
    ra, rb = linear_sum_assignment(-iou)
    ok = iou[ra, rb] >= min_iou
    return np.stack([ra[ok], rb[ok]], 1).astype(np.int64), iou[ra[ok], rb[ok]]


def _bev(t: pa.Table) -> NDArray:
    return np.stack([t.column(c).to_numpy() for c in ("x", "y", "length", "width", "yaw")], 1)


@dataclass
class FusionResult:
    """Fused boxes and counts: matched, geometry taken from LiDAR, dropped/kept LiDAR-only."""

    boxes: pa.Table
    stats: dict[str, int] = field(default_factory=dict)


def fuse_boxes(cm3d: pa.Table, lidar: pa.Table, calibration: ScoreCalibration, config: FusionConfig,
               priors: ShapePriors | None = None) -> FusionResult:
    """Late fusion of one frame's CM3D boxes with its LiDAR-only boxes (both BOX_SCHEMA, global).

    `priors` class the kept unmatched LiDAR-only boxes (fusion.unmatched_lidar_class "by_shape";
    default: the "llm" table)."""
    if not config.enabled:
        return FusionResult(cm3d, {"cm3d": cm3d.num_rows, "lidar": lidar.num_rows, "matched": 0, "fusion": 0})
    pairs, _ = match_bev(cm3d, lidar, config.match_iou)
    lidar_scores = calibration.apply(lidar.column("score").to_numpy()) if lidar.num_rows else np.zeros(0)
    cols = {name: cm3d.column(name).to_numpy(zero_copy_only=False).copy() for name in
            ("x", "y", "z", "length", "width", "height", "yaw", "heading_source")}
    cm3d_scores = cm3d.column("score").to_numpy()
    take = pairs[lidar_scores[pairs[:, 1]] > cm3d_scores[pairs[:, 0]]] if len(pairs) else pairs
    for name in ("x", "y", "z", "length", "width", "height"):
        cols[name][take[:, 0]] = lidar.column(name).to_numpy()[take[:, 1]]
    if len(take):
        # A LiDAR-only rectangle's yaw is defined mod pi: keep the one closest to CM3D's heading.
        ly, cy = lidar.column("yaw").to_numpy()[take[:, 1]], cols["yaw"][take[:, 0]].astype(np.float64)
        flip = np.abs(wrap_angle(ly - cy)) > np.pi / 2
        cols["yaw"][take[:, 0]] = wrap_angle(ly + np.where(flip, np.pi, 0.0))
        cols["heading_source"][take[:, 0]] = "fusion_lidar"
    out = with_columns(cm3d, cols)
    unmatched = np.setdiff1d(np.arange(lidar.num_rows), pairs[:, 1])
    kept = 0
    if config.keep_unmatched_lidar and len(unmatched):
        extra = unmatched_lidar_labels(lidar.take(pa.array(unmatched)), lidar_scores[unmatched], config, priors)
        kept = extra.num_rows
        out = pa.concat_tables([out, extra.cast(out.schema)])
    stats = {"cm3d": cm3d.num_rows, "lidar": lidar.num_rows, "matched": int(len(pairs)), "geometry_from_lidar": int(len(take)),
             "lidar_unmatched": int(len(unmatched)), "lidar_kept": kept}
    return FusionResult(out, stats)


def unmatched_lidar_labels(extra: pa.Table, scores: NDArray, config: FusionConfig, priors: ShapePriors | None) -> pa.Table:
    """The unmatched LiDAR-only boxes kept as labels: classed by shape (proposals) or one fixed class."""
    if config.unmatched_lidar_class == BY_SHAPE:
        return proposals_from_lidar(extra, scores, priors or load_shape_priors(), max_size_error=config.proposal_max_size_error,
                                    score_scale=config.proposal_score_scale)
    return with_columns(extra, {"class": [config.unmatched_lidar_class] * extra.num_rows, "score": scores * config.proposal_score_scale})


def lidar_only_labels(lidar: pa.Table, calibration: ScoreCalibration) -> FusionResult:
    """The labels of a frame without camera images: its LiDAR-only boxes (class "object"), scores calibrated.

    Nothing names their class, so they are scored by the class-agnostic protocol only
    (`cm3d export --class-agnostic`, `cm3d eval --protocol class-agnostic`).
    """
    out = lidar
    if lidar.num_rows:
        scores = calibration.apply(lidar.column("score").to_numpy())
        out = with_columns(lidar, {"score": scores})
    return FusionResult(out, {"lidar": lidar.num_rows, "lidar_only_frames": 1, "lidar_only_boxes": lidar.num_rows})
