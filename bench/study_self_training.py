"""Which self-training rule pays: students trained on variants of the rule, from one finished study.

Reads a finished `cm3d study label-efficiency` folder (its split, pre-trained and fine-tuned
models, pseudo-labels and ground truth), takes the fine-tuned model of the smallest budget as the
teacher, and trains one student per rule variant on the same train frames with the study's
self-training schedule, then evaluates each on the study's validation frames as detector_eval
does. A variant is <student init>_<labels>:
- init `pretrained` (the pre-trained model; the rule until 2026-12-24), `teacher` (the fine-tuned
  teacher's weights; the default now) or `scratch` (random weights: the paper's "fresh model");
- labels `0.3` / `0.5`: teacher detections scoring at least that plus the pseudo-labels no
  detection covers (`teacher_0.5` is today's default rule); `class_thresholds`: per-class
  thresholds chosen on the labelled budget frames (the teacher's F1 against their ground truth at
  2 m; never on val); `0.3_detections_only`: the detections alone;
- `pretrained_0.3_then_finetune`: `pretrained_0.3`'s student fine-tuned again on the budget's ground truth.
Writes bench/results/self_training_rules_<preset>_seed<seed>.json (a subset of --variants: a suffixed file).
Run: python bench/study_self_training.py --study DIR [--variants teacher_0.5,pretrained_0.3,...]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from assets.training_config import ModelRunConfig  # noqa: E402
from bench._common import write_results  # noqa: E402
from cm3d_pipeline.commands.study import load_preset  # noqa: E402
from cm3d_pipeline.labelstore import LabelStore  # noqa: E402
from cm3d_pipeline.training.report import EvalModel, eval_row, evaluate_checkpoint  # noqa: E402
from cm3d_pipeline.training.self_training import merge_self_training_labels  # noqa: E402
from cm3d_pipeline.training.split import TrainingSplit, budget_name  # noqa: E402
from cm3d_pipeline.training.stages import GROUND_TRUTH, PSEUDO_LABELS, teacher_predictions, train_stage  # noqa: E402
from resources.training import DetectorTraining  # noqa: E402

VARIANTS = ("pretrained_0.3", "teacher_0.3", "pretrained_0.3_then_finetune", "pretrained_class_thresholds",
            "pretrained_0.3_detections_only", "pretrained_0.5", "scratch_0.3", "teacher_class_thresholds", "teacher_0.5")


def class_thresholds(preds: dict, gt: dict, grid=np.arange(0.1, 0.71, 0.05), match_m: float = 2.0) -> dict[str, float]:
    """Per class, the score threshold maximising the teacher's F1 against ground truth (greedy BEV matching)."""
    classes = sorted({c for t in gt.values() for c in t.column("class").to_pylist()})
    out = {}
    for cls in classes:
        best = (-1.0, 0.3)
        for thr in grid:
            tp = fp = fn = 0
            for ref, g in gt.items():
                p = preds[ref]
                p = p.filter(pc.and_(pc.equal(p.column("class"), cls), pc.greater_equal(p.column("score"), float(thr))))
                g = g.filter(pc.equal(g.column("class"), cls))
                pxy = np.stack([p.column("x").to_numpy(), p.column("y").to_numpy()], 1) if p.num_rows else np.zeros((0, 2))
                gxy = np.stack([g.column("x").to_numpy(), g.column("y").to_numpy()], 1) if g.num_rows else np.zeros((0, 2))
                order = np.argsort(-p.column("score").to_numpy()) if p.num_rows else []
                free = np.ones(len(gxy), bool)
                for i in order:
                    d = np.linalg.norm(gxy - pxy[i], axis=1) if len(gxy) else np.zeros(0)
                    d[~free] = np.inf
                    if len(d) and d.min() < match_m:
                        free[int(d.argmin())] = False
                        tp += 1
                    else:
                        fp += 1
                fn += int(free.sum())
            f1 = 2 * tp / max(1, 2 * tp + fp + fn)
            if f1 > best[0]:
                best = (f1, float(thr))
        out[cls] = round(best[1], 2)
    return out


def merge_per_class(pred: pa.Table, pseudo: pa.Table, thresholds: dict[str, float], default: float) -> pa.Table:
    """The merge rule with a per-class score threshold (detections below their class's are dropped first)."""
    if pred.num_rows:
        thr = np.array([thresholds.get(c, default) for c in pred.column("class").to_pylist()])
        pred = pred.filter(pa.array(pred.column("score").to_numpy() >= thr))
    return merge_self_training_labels(pred, pseudo, score_threshold=0.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--study", required=True, type=Path)
    parser.add_argument("--variants", default=",".join(VARIANTS))
    args = parser.parse_args()
    study = json.loads((args.study / "study.json").read_text())["params"]
    preset = load_preset(study["preset"])
    label_root, log_dir = args.study / "labels", args.study / "logs"
    store = LabelStore(label_root)
    split = TrainingSplit.from_dict(store.read("training_split"))
    budget = budget_name(min(study["budgets_pct"]))
    teacher, pretrained = store.read("finetuned_detector", budget), store.read("pretrained_detector")
    training = DetectorTraining.from_overrides(preset["training_preset"], {**preset["training_overrides"], "optim.seed": study["seed"]})
    st_config = training.config(**ModelRunConfig(**preset["stages"]["self_trained_detector"]).overrides(False))
    ft_config = training.config(**ModelRunConfig(**preset["stages"]["finetuned_detector"]).overrides(True))
    max_range = preset["eval_max_range_m"] or None
    unlabelled, labelled = split.unlabelled(budget), split.labelled[budget]

    started = time.perf_counter()
    preds = teacher_predictions(teacher, list(unlabelled) + list(labelled), log_dir=log_dir, label_root=label_root)
    pseudo = {r: store.read(PSEUDO_LABELS, r.scene, r.key) for r in unlabelled}
    gt = {r: store.read(GROUND_TRUTH, r.scene, r.key) for r in labelled}
    thresholds = class_thresholds({r: preds[r] for r in labelled}, gt)
    print(f"teacher predictions of {len(preds)} frames in {time.perf_counter() - started:.0f} s; class thresholds {thresholds}")

    def write_labels(name: str, rule) -> str:
        asset = f"rule_{name}_self_training_labels"
        for r in unlabelled:
            store.write(asset, rule(preds[r], pseudo[r]), r.scene, r.key)
        for r in labelled:
            store.write(asset, gt[r], r.scene, r.key)
        return asset

    rules = {
        "0.3": lambda p, q: merge_self_training_labels(p, q, score_threshold=0.3),
        "0.5": lambda p, q: merge_self_training_labels(p, q, score_threshold=0.5),
        "class_thresholds": lambda p, q: merge_per_class(p, q, thresholds, 0.3),
        "0.3_detections_only": lambda p, q: p.filter(pc.greater_equal(p.column("score"), 0.3)),
    }
    inits = {"pretrained": pretrained, "teacher": teacher, "scratch": None}
    targets: dict[str, str] = {}
    students: dict[str, dict] = {}
    rows = []

    def evaluate(name: str, record: dict, seconds: float) -> None:
        report = evaluate_checkpoint(record["checkpoint"], str(log_dir), str(label_root), list(split.val_frames), max_range=max_range)
        row = eval_row(EvalModel(name, float(min(study["budgets_pct"])), "pseudo_pretrained", 1, record), report)
        row.update(variant=name, train_seconds=round(seconds, 1))
        rows.append({k: v for k, v in row.items() if k not in ("per_class_AP",)})
        print(f"{name}: mAP {row['mAP']:.3f} NDS {row['NDS']:.3f} ({seconds:.0f} s)", flush=True)

    evaluate("teacher (fine-tuned 1x)", teacher, 0.0)
    for name in [v.strip() for v in args.variants.split(",") if v.strip()]:
        init_name, _, rule = name.partition("_")
        rule = rule.removesuffix("_then_finetune")
        if init_name not in inits or rule not in rules:
            raise SystemExit(f"--variants: unknown variant {name!r}; available: {', '.join(VARIANTS)}")
        if rule not in targets:
            targets[rule] = write_labels(rule, rules[rule])
        t = time.perf_counter()
        if name.endswith("_then_finetune"):
            first = name.removesuffix("_then_finetune")
            student = students.get(first) or train_stage(f"rule_{first}_student", None, st_config, log_dir=log_dir,
                                                         label_root=label_root, targets=targets[rule],
                                                         frames=split.train_frames, init=inits[init_name])
            record = train_stage(f"rule_{name}_student", None, ft_config, log_dir=log_dir, label_root=label_root,
                                 targets=GROUND_TRUTH, frames=labelled, init=student)
        else:
            record = train_stage(f"rule_{name}_student", None, st_config, log_dir=log_dir, label_root=label_root,
                                 targets=targets[rule], frames=split.train_frames, init=inits[init_name])
            students[name] = record
        evaluate(name, record, time.perf_counter() - t)
    name = f"self_training_rules_{study['preset']}_seed{study['seed']}"
    if args.variants != ",".join(VARIANTS):  # a subset: its own file, the full comparison stays
        name += "_" + "_".join(sorted(v.strip().replace(".", "") for v in args.variants.split(",") if v.strip()))[:80]
    path = write_results(name,
                         {"study": str(args.study), "budget": budget, "class_thresholds": thresholds, "rows": rows})
    print(f"written: {path}")


if __name__ == "__main__":
    main()
