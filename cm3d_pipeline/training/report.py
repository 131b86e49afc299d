"""Evaluating trained detectors on validation frames, and the label-efficiency table and plots.

A row is one model: its label budget (percent of the train frames with ground truth), its
initialisation ("scratch" or "pseudo_pretrained"), its self-training round (0 = none), its recipe
(fine-tuning schedule multiple, copy-paste in pre-training and in its own training) and the
nuScenes metrics on the validation frames (mAP, NDS and the five TP errors). The zero-shot
pre-trained model is budget 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import cv2
import numpy as np
import pyarrow as pa

from cm3d_pipeline.evaluation.config import TP_ERROR_NAMES
from cm3d_pipeline.evaluation.pseudo_labels import evaluate_box_tables
from cm3d_pipeline.evaluation.runner import EvaluationReport
from cm3d_pipeline.labelstore import LabelStore
from cm3d_pipeline.training.errors import TrainingDataError
from cm3d_pipeline.training.frames import FrameReader, FrameRef, check_box_table


def evaluate_checkpoint(checkpoint: str, log_dir: str, label_root: str, frames: Sequence[FrameRef], *,
                        gt_asset: str = "ground_truth_boxes", max_range: float | None = None,
                        device: str = "cpu") -> EvaluationReport:
    """A checkpoint's predictions on `frames` against the stored ground truth of those frames.

    Raises:
        TrainingDataError: a frame has no stored ground truth (named).
    """
    from cm3d_pipeline.training.predict import load_detector, predict_frames  # torch: loaded only to evaluate

    store = LabelStore(label_root)
    missing = [str(r) for r in frames if store.find(gt_asset, r.scene, r.key) is None]
    if missing:
        raise TrainingDataError(f"evaluation: {len(missing)} validation frames have no {gt_asset} ({', '.join(missing[:8])})")
    detector = load_detector(checkpoint, device)
    reader = FrameReader(log_dir, detector.config.data, labels=store)
    try:
        pred = predict_frames(detector, reader, frames)
        samples = [reader.sample(r) for r in frames]
    finally:
        reader.close()
    gt = pa.concat_tables([check_box_table(store.read(gt_asset, r.scene, r.key), f"{gt_asset} {r}") for r in frames])
    return evaluate_box_tables(pa.concat_tables(list(pred.values())), gt, samples, max_range=max_range)


@dataclass(frozen=True)
class EvalModel:
    """One model of the label-efficiency table and the recipe that made it.

    Attributes:
        asset: the model asset (and partition) evaluated, e.g. "finetuned_detector[5pct]".
        budget_pct: label budget (0 for the zero-shot pre-trained model).
        init: "scratch" or "pseudo_pretrained".
        round: self-training round (0 = none).
        record: the model asset's record (checkpoint, sha256, config, kind).
        schedule: multiple of the fine-tuning schedule (epochs and minimum steps) it trained for.
        copy_paste_pretrain: whether the pre-training it descends from pasted objects (None: scratch).
        variant: None for the table's main models; "schedule" or "copy_paste" for the study's recipe variants.
    """

    asset: str
    budget_pct: float
    init: str
    round: int
    record: Mapping[str, Any]
    schedule: int = 1
    copy_paste_pretrain: bool | None = None
    variant: str | None = None


def copy_paste_of(record: Mapping[str, Any]) -> bool:
    """Whether a model record's own training pasted objects (its stored config)."""
    return bool(record.get("config", {}).get("augment", {}).get("copy_paste", False))


def eval_row(model: EvalModel, report: EvaluationReport) -> dict[str, Any]:
    """One row of the table (the JSON contract's fields first).

    `model`, the kind, is in the row only when it is not CenterPoint (the contract: a row without
    `model` is a CenterPoint). `copy_paste_finetune` is whether the model's own training pasted
    objects (off for self-trained students and the zero-shot model); TP errors the devkit leaves
    undefined (no true positive) are null.
    """
    metrics = report.to_dict()
    row = {"budget_pct": model.budget_pct, "init": model.init, "round": model.round, "mAP": float(metrics["mAP"]),
           "NDS": float(metrics["NDS"]), "asset": model.asset, "checkpoint_sha256": model.record["sha256"],
           **{k: None if metrics.get(k) is None else float(metrics[k]) for k in TP_ERROR_NAMES},
           "schedule": model.schedule, "copy_paste_pretrain": model.copy_paste_pretrain,
           "copy_paste_finetune": copy_paste_of(model.record) if model.budget_pct > 0 else False, "variant": model.variant,
           "per_class_AP": {c: float(np.mean(list(v.values()))) for c, v in report.metrics.label_aps.items()},
           "samples": report.num_samples}
    kind = model.record.get("model", "centerpoint")
    if kind != "centerpoint":
        row["model"] = kind
    return row


def markdown_table(rows: Sequence[dict[str, Any]]) -> str:
    """The rows as a Markdown table, by budget then init then round."""
    lines = ["| budget | init | round | mAP | NDS | asset |", "|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (r["budget_pct"], r["init"], r["round"])):
        lines.append(f"| {r['budget_pct']:g} % | {r['init']} | {r['round']} | {r['mAP']:.3f} | {r['NDS']:.3f} | {r['asset']} |")
    return "\n".join(lines)


_SERIES = (("scratch", 0, (214, 39, 40)), ("pseudo_pretrained", 0, (31, 119, 180)), ("pseudo_pretrained", 1, (44, 160, 44)),
           ("pseudo_pretrained", 2, (148, 103, 189)), ("pseudo_pretrained", 3, (140, 86, 75)))


def label_efficiency_png(rows: Sequence[dict[str, Any]], size: tuple[int, int] = (560, 360)) -> bytes:
    """PNG: mAP against label budget (log x axis), one line each for scratch, pre-trained, self-trained."""
    width, height = size
    left, right, top, bottom = 55, 170, 20, 45
    img = np.full((height, width, 3), 255, np.uint8)
    x0, y0, x1, y1 = left, height - bottom, width - right, top
    budgets = sorted({r["budget_pct"] for r in rows if r["budget_pct"] > 0}) or [100.0]
    lo, hi = np.log10(min(budgets)), np.log10(max(budgets))
    span = hi - lo or 1.0
    top_map = max([r["mAP"] for r in rows] + [0.05]) * 1.1

    def px(b: float, m: float) -> tuple[int, int]:
        return (int(x0 + (np.log10(b) - lo) / span * (x1 - x0)), int(y0 - m / top_map * (y0 - y1)))

    cv2.rectangle(img, (x0, y1), (x1, y0), (0, 0, 0), 1)
    for b in budgets:
        cv2.putText(img, f"{b:g}%", (px(b, 0)[0] - 12, y0 + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    for m in np.linspace(0, top_map, 5):
        cv2.putText(img, f"{m:.3f}", (8, px(budgets[0], m)[1] + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    cv2.putText(img, "label budget (% of train frames)", (x0 + 40, height - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    cv2.putText(img, "val mAP", (x0 + 4, y1 + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    legend = 0
    for init, round_, colour in _SERIES:
        pts = sorted((r["budget_pct"], r["mAP"]) for r in rows if r["init"] == init and r["round"] == round_ and r["budget_pct"] > 0)
        if not pts:
            continue
        poly = np.array([px(b, m) for b, m in pts], np.int32)
        cv2.polylines(img, [poly], False, colour, 2, cv2.LINE_AA)
        for p in poly:
            cv2.circle(img, tuple(int(v) for v in p), 3, colour, -1)
        name = f"self-trained r{round_}" if round_ else {"scratch": "scratch", "pseudo_pretrained": "pre-trained"}[init]
        cv2.putText(img, name, (x1 + 8, y1 + 14 + 16 * legend), cv2.FONT_HERSHEY_SIMPLEX, 0.42, colour, 1, cv2.LINE_AA)
        legend += 1
    ok, png = cv2.imencode(".png", img[:, :, ::-1])
    return png.tobytes()


def schedules_and_rounds(rows: Sequence[dict[str, Any]], budget: float) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """At one budget, the pre-trained model's fine-tunes by schedule multiple (1x, 2x, ...) and its
    self-training rounds by round: the rows of "longer fine-tuning vs self-training"."""
    at = [r for r in rows if r["budget_pct"] == budget and r["init"] == "pseudo_pretrained" and r.get("variant") != "copy_paste"]
    fine = sorted((r for r in at if r["round"] == 0), key=lambda r: r.get("schedule", 1))
    return fine, sorted((r for r in at if r["round"] > 0), key=lambda r: r["round"])


def schedule_vs_rounds_png(rows: Sequence[dict[str, Any]], size: tuple[int, int] = (560, 300)) -> bytes:
    """PNG: val mAP as bars at the smallest budget: the fine-tune at 1x..kx its schedule, then 1x + self-training R1..Rn."""
    budget = min((r["budget_pct"] for r in rows if r["budget_pct"] > 0), default=0.0)
    fine, rounds = schedules_and_rounds(rows, budget)
    bars = [(f"{r.get('schedule', 1)}x", r["mAP"], (31, 119, 180)) for r in fine]
    bars += [(f"R{r['round']}", r["mAP"], (44, 160, 44)) for r in rounds]
    width, height = size
    left, bottom, top = 55, 45, 25
    img = np.full((height, width, 3), 255, np.uint8)
    y0, y1 = height - bottom, top
    top_map = max([m for _, m, _ in bars] + [0.05]) * 1.15
    step = (width - left - 20) / max(1, len(bars))
    cv2.line(img, (left, y0), (width - 20, y0), (0, 0, 0), 1)
    for i, (name, m, colour) in enumerate(bars):
        xa, xb = int(left + i * step + step * 0.15), int(left + (i + 1) * step - step * 0.15)
        ya = int(y0 - m / top_map * (y0 - y1))
        cv2.rectangle(img, (xa, ya), (xb, y0), colour, -1)
        cv2.putText(img, f"{m:.3f}", (xa, ya - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, name, (xa + 2, y0 + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"val mAP at {budget:g} %: fine-tuned 1x..kx (blue) vs 1x + self-training rounds (green)",
                (8, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    ok, png = cv2.imencode(".png", img[:, :, ::-1])
    return png.tobytes()
