"""Human-readable tables of evaluation results (the text `cm3d eval` prints)."""

from __future__ import annotations

import math

from cm3d_pipeline.evaluation.config import TP_METRIC_LABELS, TP_METRICS
from cm3d_pipeline.evaluation.metrics import DetectionMetrics
from cm3d_pipeline.evaluation.runner import EvaluationReport
from cm3d_pipeline.evaluation.waymo import WaymoMetrics


def format_report(report: EvaluationReport) -> str:
    """The summary and per-class table of a report, as text ending with a newline."""
    lines = [f"protocol: {report.protocol}   samples: {report.num_samples}   "
             f"GT boxes: {report.gt_counts.after_bike_racks}   predictions: {report.pred_counts.after_bike_racks}"]
    if report.max_range is not None:
        lines.append(f"range cap: {report.max_range:g} m")
    if report.missing_samples:
        shown = ", ".join(report.missing_samples[:5]) + (", ..." if len(report.missing_samples) > 5 else "")
        lines.append(f"NOTE: {len(report.missing_samples)} ground-truth samples had no predictions and were "
                     f"left out (--allow-missing-samples): {shown}")
    if report.gt_counts.after_bike_racks == 0:
        lines.append(_no_ground_truth_note(report))
    if isinstance(report.metrics, WaymoMetrics):
        lines += _waymo_lines(report.metrics)
    else:
        lines += _detection_lines(report.metrics)
    return "\n".join(lines) + "\n"


def _no_ground_truth_note(report: EvaluationReport) -> str:
    """Why no ground-truth box was left to evaluate (every AP is then 0 by definition)."""
    c = report.gt_counts
    if c.total == 0:
        why = "the ground-truth file holds no boxes of the evaluated classes"
    else:
        cap = f" or --max-range {report.max_range:g} m" if report.max_range else ""
        dropped = [(c.total - c.after_range, f"beyond the class ranges{cap}"),
                   (c.after_range - c.after_points, "with no LiDAR or radar point"),
                   (c.after_points - c.after_bike_racks, "bicycles/motorcycles in bike racks")]
        why = f"of its {c.total} boxes, " + ", ".join(f"{n} {what}" for n, what in dropped if n) + " (the protocol's filters)"
    return f"NOTE: no ground-truth box is evaluable: {why}; every AP below is 0 by definition"


def _fmt(value: float) -> str:
    return "   nan" if math.isnan(value) else f"{value:6.4f}"


def _detection_lines(m: DetectionMetrics) -> list[str]:
    errors = m.tp_errors
    lines = [f"mAP:  {_fmt(m.mean_ap)}"]
    lines += [f"{TP_METRIC_LABELS[k]}: {_fmt(errors[k])}" for k in TP_METRICS]
    lines.append(f"NDS:  {_fmt(m.nd_score)}")
    ths = list(next(iter(m.label_aps.values())).keys()) if m.label_aps else []
    head = f"{'class':<22}{'AP':>7}" + "".join(f"{'@' + format(t, 'g'):>7}" for t in ths)
    head += "".join(f"{TP_METRIC_LABELS[k][1:]:>7}" for k in TP_METRICS)
    lines += ["", head, "-" * len(head)]
    mean_aps = m.mean_dist_aps
    for name, aps in m.label_aps.items():
        row = f"{name:<22}{_fmt(mean_aps[name]):>7}" + "".join(f"{_fmt(aps[t]):>7}" for t in ths)
        row += "".join(f"{_fmt(m.label_tp_errors[name][k]):>7}" for k in TP_METRICS)
        lines.append(row)
    return lines


def _waymo_lines(m: WaymoMetrics) -> list[str]:
    lines = [f"mAP:  {_fmt(m.mean_ap)}", f"mAPH: {_fmt(m.mean_aph)}", ""]
    head = f"{'class':<22}{'IoU':>6}{'AP':>8}{'APH':>8}{'GT':>8}{'pred':>8}{'TP':>8}"
    lines += [head, "-" * len(head)]
    for name, r in m.per_class.items():
        lines.append(f"{name:<22}{r.iou_threshold:>6.2f}{_fmt(r.ap):>8}{_fmt(r.aph):>8}"
                     f"{r.num_gt:>8}{r.num_pred:>8}{r.num_tp:>8}")
    return lines
