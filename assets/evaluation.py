"""Pseudo-label quality: the nuScenes metrics of fused_pseudo_labels against ground truth, and the ablation."""

import base64
from pathlib import Path

import dagster as dg
import pyarrow as pa
import pyarrow.compute as pc

from assets._frames import scene_boxes, scene_failures
from assets.partitions import SCENE_OF_FRAME, SCENES
from cm3d_pipeline import paths
from cm3d_pipeline.boxes import classified
from cm3d_pipeline.errors import Cm3dError
from cm3d_pipeline.evaluation.ablation_table import collect_table, markdown_table
from cm3d_pipeline.evaluation.pseudo_labels import evaluate_box_tables, pr_curve_png, samples_from_manifest
from cm3d_pipeline.evaluation.runner import EvaluationReport
from cm3d_pipeline.labeling.config import ablation_configs
from cm3d_pipeline.scenes import frame_index

PREDICTIONS = "fused_pseudo_labels"


def _report_metadata(report: EvaluationReport) -> dict[str, object]:
    metrics = report.to_dict()
    aps = report.metrics.label_aps
    rows = ["| class | AP@0.5 | AP@1 | AP@2 | AP@4 |", "|---|---|---|---|---|"]
    rows += [f"| {c} | " + " | ".join(f"{aps[c][t]:.3f}" for t in sorted(aps[c])) + " |" for c in sorted(aps)]
    png = base64.b64encode(pr_curve_png(report)).decode()
    return {
        "mAP": float(metrics["mAP"]), "NDS": float(metrics["NDS"]), "samples": report.num_samples,
        "per_class_AP": dg.MetadataValue.md("\n".join(rows)),
        "pr_curves": dg.MetadataValue.md(f"![precision-recall at 2 m](data:image/png;base64,{png})"),
    }


def _without_failed(scene: str, manifest: dict, gt: pa.Table, labels: dict) -> tuple[pa.Table, list, dict[str, str]]:
    """A scene's ground truth and samples without the keyframes whose labels failed alone (they
    have no labels to score), and those frames' errors."""
    failed = scene_failures(scene, labels)
    samples = samples_from_manifest(manifest)
    if not failed:
        return gt, samples, {}
    gone = {frame_index(f) for f in failed}
    keep = pc.invert(pc.is_in(gt.column("frame"), pa.array(sorted(gone), pa.int32())))
    return gt.filter(keep), [s for s in samples if s.frame not in gone], {f: v.line for f, v in failed.items()}


def _evaluate(pred: pa.Table, gt: pa.Table, samples: list) -> tuple[EvaluationReport, dict]:
    """The nuScenes report of the classified boxes, and the result dict with the class-agnostic
    metrics of every box (the LiDAR-only "object" labels of camera-less keyframes included)."""
    with_class = classified(pred)
    report = evaluate_box_tables(with_class, gt, samples)
    agnostic = evaluate_box_tables(pred, gt, samples, protocol="class-agnostic").to_dict()
    return report, {**report.to_dict(), "class_agnostic": {k: agnostic[k] for k in ("mAP", "NDS", "per_class_AP")},
                    "class_agnostic_boxes": pred.num_rows - with_class.num_rows}


@dg.asset(
    partitions_def=SCENES,
    ins={PREDICTIONS: dg.AssetIn(partition_mapping=SCENE_OF_FRAME), "scene_ground_truth": dg.AssetIn(), "scene_manifest": dg.AssetIn()},
    code_version="2",
    group_name="evaluation",
    backfill_policy=dg.BackfillPolicy.single_run(),
)
def pseudo_label_eval(
    context: dg.AssetExecutionContext, fused_pseudo_labels: dict, scene_ground_truth: dict, scene_manifest: dict
) -> dict[str, dict]:
    """nuScenes metrics (mAP, NDS, TP errors, per-class AP) of each scene's pseudo-labels, and their
    class-agnostic mAP/NDS (which also scores the LiDAR-only labels of camera-less keyframes); PR curves in the UI."""
    out: dict[str, dict] = {}
    last_report = None
    for scene, manifest in scene_manifest.items():
        if not manifest["has_annotations"]:
            out[scene] = {"evaluated": False, "reason": "the log has no ground truth"}
            continue
        pred = scene_boxes(PREDICTIONS, scene, manifest, fused_pseudo_labels)
        gt, samples, failed = _without_failed(scene, manifest, scene_ground_truth[scene], fused_pseudo_labels)
        last_report, result = _evaluate(pred, gt, samples)
        out[scene] = {"evaluated": True, **result, **({"frames_failed_alone": failed} if failed else {})}
    if len(out) == 1 and last_report is not None:
        context.add_output_metadata({**_report_metadata(last_report), "class_agnostic_mAP": float(result["class_agnostic"]["mAP"])})
    else:
        context.add_output_metadata({"scenes": len(out), "evaluated": sum(v["evaluated"] for v in out.values())})
    return out


@dg.asset(
    ins={
        PREDICTIONS: dg.AssetIn(partition_mapping=dg.AllPartitionMapping()),
        "scene_ground_truth": dg.AssetIn(partition_mapping=dg.AllPartitionMapping()),
        "scene_manifest": dg.AssetIn(partition_mapping=dg.AllPartitionMapping()),
    },
    code_version="2",
    group_name="evaluation",
)
def pseudo_label_eval_all(
    context: dg.AssetExecutionContext, fused_pseudo_labels: dict, scene_ground_truth: dict, scene_manifest: dict
) -> dict:
    """The same metrics over every scene that has ground truth, as one evaluation."""
    preds, gts, samples = [], [], []
    for scene, manifest in sorted(scene_manifest.items()):
        if not manifest["has_annotations"] or scene not in scene_ground_truth:
            continue
        preds.append(scene_boxes(PREDICTIONS, scene, manifest, fused_pseudo_labels))
        gt, scene_samples, _ = _without_failed(scene, manifest, scene_ground_truth[scene], fused_pseudo_labels)
        gts.append(gt)
        samples += scene_samples
    if not samples:
        context.add_output_metadata({"evaluated": False})
        return {"evaluated": False, "reason": "no scene with ground truth"}
    report, result = _evaluate(pa.concat_tables(preds), pa.concat_tables(gts), samples)
    context.add_output_metadata({"scenes": len(gts), **_report_metadata(report),
                                 "class_agnostic_mAP": float(result["class_agnostic"]["mAP"])})
    return {"evaluated": True, "scenes": len(gts), **result}



class AblationConfig(dg.Config):
    """Where `cm3d ablation` wrote its rows, and which rows the table shows (empty: all)."""

    out_dir: str = ""  # "" = <data root>/ablation
    rows: list[str] = []


@dg.asset(code_version="2", group_name="evaluation")
def ablation_table(context: dg.AssetExecutionContext, config: AblationConfig) -> list[dict]:
    """The refinement ablation of METHOD.md from the rows `cm3d ablation` ran (each row's runs are
    ordinary Dagster runs into its own label store under out_dir): mAP/NDS per row."""
    rows = list(ablation_configs())
    unknown = sorted(set(config.rows) - set(rows))
    if unknown:
        raise dg.Failure(f"unknown ablation rows {unknown}; choose from {rows}")
    out = Path(config.out_dir) if config.out_dir else paths.data_root() / "ablation"
    try:
        table = collect_table(out, list(config.rows) or rows)
    except Cm3dError as exc:
        raise dg.Failure(str(exc)) from exc
    context.add_output_metadata({"table": dg.MetadataValue.md(markdown_table(table)), "out_dir": dg.MetadataValue.path(str(out))})
    return table
