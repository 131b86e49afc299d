"""`cm3d study label-efficiency`: the paper's label-efficiency table, regenerated on synthetic drives.

It generates seeded synthetic scenes, runs the labeling DAG through Dagster as a user would
(offline backends: the ORACLE 2D detector, i.e. projected ground truth with noise and misses,
and the preset's segmenter; no offline detector sees the synthetic world's plain shapes), then
the training chain through Dagster (split, pre-train on fused_pseudo_labels, fine-tune and
scratch per label budget, self-training rounds, detector_eval), and writes
`<out>/label_efficiency.json`, `.md` and `.png`. Study presets are data:
`cm3d_pipeline/data/study_presets/<name>.json`. With `--models centerpoint,bevfusion,bevfusion-c`
the chain runs again per camera model (its sibling assets, `bevfusion_*`, on the same split; BEVFusion's
pre-training starts from CenterPoint's pretrained_detector) and adds that model's rows, with `model`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import shutil
import time
from importlib import resources
from pathlib import Path
from typing import Any

from cm3d_pipeline import config_codec
from cm3d_pipeline.atomic import atomic_write, atomic_write_json, atomic_write_text
from cm3d_pipeline.errors import Cm3dError
from cm3d_pipeline.evaluation.config import TP_ERROR_NAMES
from cm3d_pipeline.orchestration.quiet import prepare_instance_home
from cm3d_pipeline.training.camera_config import MODEL_KINDS, model_kinds

logger = logging.getLogger(__name__)


def preset_names() -> list[str]:
    return config_codec.preset_names("study_presets")


def load_preset(name: str) -> dict[str, Any]:
    """A study preset (scene counts, world, backends, detector, schedules, evaluation range)."""
    if name not in preset_names():
        raise Cm3dError(f"study preset {name!r} is unknown; available: {', '.join(preset_names())}")
    doc = json.loads(resources.files("cm3d_pipeline.data").joinpath("study_presets").joinpath(f"{name}.json").read_text())
    doc.pop("_doc", None)
    check_model_stages(doc, name)
    return doc


def check_model_stages(doc: dict[str, Any], name: str) -> None:
    """A preset's `model_stages` ({model: {stage: settings}}, laid over `stages` for that model's
    chain) may name only known models and the preset's stages."""
    for model, stages in doc.get("model_stages", {}).items():
        if model not in MODEL_KINDS:
            raise Cm3dError(f"study preset {name!r}: model_stages names unknown model {model!r}; available: {', '.join(MODEL_KINDS)}")
        unknown = sorted(set(stages) - set(doc["stages"]))
        if unknown:
            raise Cm3dError(f"study preset {name!r}: model_stages[{model!r}] names unknown stage {unknown[0]!r}; "
                            f"stages: {', '.join(doc['stages'])}")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="study", required=True, metavar="STUDY")
    p = sub.add_parser("label-efficiency", help="scratch vs pseudo-label pre-training vs self-training at several label budgets",
                       description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, type=Path, help="study folder (logs, labels, Dagster instance, results)")
    p.add_argument("--preset", default="ci", choices=preset_names(),
                   help="ci (about 15 min on 2 CPU cores, default), full (hours, resumable), smoke (the tests' one-minute run)")
    p.add_argument("--budgets", help="label budgets in percent of the train frames, comma-separated "
                                     "(default: the preset's, else 5,10,20,100)")
    p.add_argument("--rounds", type=int, help="self-training rounds at the smallest budget (default: the preset's, else 1; 0 = none)")
    p.add_argument("--schedules", help="fine-tuning schedule multiples at the smallest budget, comma-separated, starting at 1 "
                                       "(e.g. 1,2,3,4: the fine-tune at 1x-4x its epochs and steps; default: the preset's, else 1)")
    p.add_argument("--copy-paste-grid", action=argparse.BooleanOptionalAction, default=None,
                   help="add the four combinations of copy-paste in pre-training x in fine-tuning at the smallest budget "
                        "(CenterPoint; default: the preset's)")
    p.add_argument("--seed", type=int, default=0, help="seeds the world, the split, the sampling and the training (default 0)")
    p.add_argument("--models", default="centerpoint",
                   help=f"model kinds, comma-separated, centerpoint among them ({', '.join(MODEL_KINDS)}; default centerpoint); "
                        "each camera model adds rows with a `model` field and a zero-shot row")
    p.add_argument("--resume", action="store_true",
                   help="continue a stopped study in --out (same preset, budgets, rounds, seed and models): finished stages are "
                        "kept, a stopped training run resumes from its checkpoint")


def parse_models(text: str) -> list[str]:
    """The `--models` list (training.camera_config.model_kinds: CenterPoint first).

    Raises:
        Cm3dError: naming `--models` and the bad entry.
    """
    try:
        return model_kinds(text)
    except ValueError as exc:
        raise Cm3dError(f"--models: {exc}") from None


def parse_budgets(text: str) -> list[float]:
    """The `--budgets` list: percentages in (0, 100], each once (raises Cm3dError naming `--budgets`)."""
    try:
        budgets = [float(b) for b in text.split(",") if b.strip()]
    except ValueError:
        raise Cm3dError(f"--budgets {text!r}: comma-separated percentages, e.g. 5,10,20,100") from None
    if not budgets or any(not 0 < b <= 100 for b in budgets) or len(set(budgets)) != len(budgets):
        raise Cm3dError(f"--budgets {text!r}: each budget once, in (0, 100] percent of the train frames")
    return sorted(budgets)


def parse_schedules(text: str) -> list[int]:
    """The `--schedules` list: whole multiples, ascending, starting at 1 (raises Cm3dError naming `--schedules`)."""
    try:
        schedules = [int(k) for k in text.split(",") if k.strip()]
    except ValueError:
        raise Cm3dError(f"--schedules {text!r}: comma-separated whole multiples, e.g. 1,2,3,4") from None
    if not schedules or schedules[0] != 1 or any(b <= a for a, b in zip(schedules, schedules[1:])):
        raise Cm3dError(f"--schedules {text!r}: ascending whole multiples starting at 1 (1 is the fine-tune itself), e.g. 1,2,3,4")
    return schedules


def run(args: argparse.Namespace) -> int:
    if args.rounds is not None and args.rounds < 0:
        raise Cm3dError(f"--rounds must be >= 0, got {args.rounds}")
    doc = run_label_efficiency(args.out, preset=args.preset, budgets=parse_budgets(args.budgets) if args.budgets else None,
                               rounds=args.rounds, seed=args.seed, resume=args.resume, models=parse_models(args.models),
                               schedules=parse_schedules(args.schedules) if args.schedules else None,
                               copy_paste_grid=args.copy_paste_grid)
    print(markdown(doc))
    print(f"written: {args.out / 'label_efficiency.json'}, {args.out / 'label_efficiency.md'}")
    return 0


STATE_NAME = "study.json"
_PARAM_DEFAULTS = {"models": ["centerpoint"], "schedules": [1], "copy_paste_grid": False}  # study.json written before these options


def _study_state(out: Path, params: dict[str, Any], resume: bool) -> dict[str, Any]:
    """The study's progress file: its parameters, the steps done and their seconds (fresh unless resuming)."""
    path = out / STATE_NAME
    if not resume:
        return {"params": params, "completed": [], "stage_seconds": {}, "elapsed_s": 0.0}
    if not path.is_file():
        raise Cm3dError(f"nothing to resume in {out}: no {STATE_NAME}; run the study without --resume")
    state = json.loads(path.read_text())
    for name, value in params.items():
        stored = state["params"].get(name, _PARAM_DEFAULTS.get(name))
        if stored != value:
            raise Cm3dError(f"{path}: the stopped study has {name} {stored!r}, not {value!r}; "
                            f"resume it with the same options or start over without --resume")
    return state


def run_label_efficiency(out_dir: str | Path, *, preset: str = "ci", budgets: list[float] | None = None, rounds: int | None = None,
                         seed: int = 0, resume: bool = False, models: list[str] | None = None, schedules: list[int] | None = None,
                         copy_paste_grid: bool | None = None) -> dict[str, Any]:
    """Run the study into `out_dir` and return the JSON document.

    `budgets`, `rounds`, `schedules` and `copy_paste_grid` left None take the preset's values
    (else 5,10,20,100 / 1 / [1] / off). `models` (default ["centerpoint"]; see parse_models): after
    CenterPoint's chain, each camera model's chain, whose rows carry `model` and include its
    zero-shot row (budget_pct 0). Rounds and recipe variants are at the smallest budget.

    Without `resume` the folder's logs, labels and Dagster instance are regenerated; with it, the
    steps `<out>/study.json` records as done are kept and the training chain skips what is materialized.
    """
    import dagster as dg

    from assets.training import build_training_graph
    from assets.training_recipes import Recipes
    from cm3d_pipeline.labelstore import LabelStore
    from cm3d_pipeline.orchestration.local_runs import StageRunResult, run_scenes, run_training_chain
    from cm3d_pipeline.synth import SynthConfig, generate_scenes
    from cm3d_pipeline.training.report import label_efficiency_png, schedule_vs_rounds_png
    from cm3d_pipeline.training.split import DEFAULT_BUDGETS_PCT, budget_name
    from resources.models import ORACLE_ERRORS, Detector2D, Segmenter
    from resources.training import DetectorTraining

    p = load_preset(preset)
    models = parse_models(",".join(models or ["centerpoint"]))
    budgets = sorted(float(b) for b in budgets or p.get("budgets_pct", DEFAULT_BUDGETS_PCT))
    rounds = p.get("rounds", 1) if rounds is None else rounds
    schedules = list(schedules or p.get("schedules", [1]))
    grid = bool(p.get("copy_paste_grid", False) if copy_paste_grid is None else copy_paste_grid)
    started = time.perf_counter()
    out = Path(out_dir).expanduser().resolve()
    log_dir, label_dir, home = out / "logs", out / "labels", out / "dagster"
    params = {"preset": preset, "budgets_pct": budgets, "rounds": rounds, "seed": seed, "models": models, "schedules": schedules,
              "copy_paste_grid": grid}
    state = _study_state(out, params, resume)
    elapsed_before = float(state["elapsed_s"])
    timings: dict[str, float] = state["stage_seconds"]

    def done(step: str, seconds: float) -> None:
        timings[step] = seconds
        state["completed"] = sorted(set(state["completed"]) | {step})
        state["elapsed_s"] = elapsed_before + time.perf_counter() - started
        atomic_write_json(out / STATE_NAME, state)

    if not resume:
        for folder in (log_dir, label_dir, home):
            if folder.exists():
                shutil.rmtree(folder)
        prepare_instance_home(home)
        atomic_write_json(out / STATE_NAME, state)
    else:
        logger.info("resuming the study in %s: done %s", out, ", ".join(state["completed"]) or "nothing")

    if "generate" not in state["completed"]:
        synth = SynthConfig().with_overrides(num_keyframes=p["keyframes"], image_width=p["image_width"], image_height=p["image_height"])
        synth = dataclasses.replace(synth, population=dataclasses.replace(synth.population, placement_radius_m=p["placement_radius_m"]))
        t = time.perf_counter()
        generate_scenes(log_dir, p["scenes"], seed=seed, config=synth)
        done("generate", time.perf_counter() - t)
        logger.info("generated %d scenes in %.0f s", p["scenes"], timings["generate"])

    instance = dg.DagsterInstance.from_config(str(home))
    if "labeling" not in state["completed"]:
        labeling = {"detector": Detector2D(backend="oracle", **ORACLE_ERRORS),
                    "segmenter": Segmenter(backend=p["segmenter"], grabcut_crop_px=128)}
        t = time.perf_counter()
        run_scenes(instance, log_dir, label_dir, resources=labeling, log_level="WARNING")
        done("labeling", time.perf_counter() - t)
    store = LabelStore(label_dir)
    pseudo = store.read("pseudo_label_eval_all")
    logger.info("labeled in %.0f s: pseudo-labels mAP %.3f", timings["labeling"], pseudo["mAP"])

    names = tuple(budget_name(b) for b in budgets)
    lidar = build_training_graph(names, rounds=rounds, recipes=Recipes(tuple(schedules), grid))
    graphs = [lidar] + [build_training_graph(names, rounds=rounds, model=m, lidar=lidar, recipes=Recipes(tuple(schedules)))
                        for m in models[1:]]
    training = DetectorTraining.from_overrides(p["training_preset"], {**p["training_overrides"], "optim.seed": seed})

    def stage_done(run: StageRunResult) -> None:
        done(run.job_name + (f"[{run.partition}]" if run.partition else ""), run.seconds)

    for graph in graphs:  # CenterPoint first: the others read its split (and BEVFusion its pretrained_detector)
        run_training_chain(instance, log_dir, label_dir, graph, resources={"detector_training": training},
                           op_config=_op_config(graph, p, seed, rounds, schedules, grid), log_level="WARNING", skip_materialized=resume,
                           on_run=stage_done)
    timings["training"] = sum(v for k, v in timings.items() if k not in ("generate", "labeling", "training"))
    evaluation = store.read("detector_eval")
    split = store.read("training_split")
    row_keys = ("budget_pct", "init", "round", "mAP", "NDS", *TP_ERROR_NAMES, "schedule", "copy_paste_pretrain", "copy_paste_finetune",
                "variant", "model", "asset", "checkpoint_sha256", "per_class_AP")
    rows = [{k: row[k] for k in row_keys if k in row} for row in evaluation["rows"]]
    for graph in graphs[1:]:  # a camera model's rows carry `model`, its zero-shot row is budget 0
        other = store.read(graph.name("detector_eval"))
        rows += [{k: row[k] for k in row_keys if k in row} for row in other["rows"] + [other["zero_shot"]]]
    doc = {
        "rows": rows,
        "zero_shot": {k: evaluation["zero_shot"][k] for k in ("mAP", "NDS", "asset")},
        "preset": preset, "seed": seed, "budgets_pct": budgets, "rounds": rounds, "models": models, "schedules": schedules,
        "copy_paste_grid": grid,
        "seconds": elapsed_before + time.perf_counter() - started, "stage_seconds": timings, "resumed": resume,
        "pseudo_labels": {"mAP": pseudo["mAP"], "NDS": pseudo["NDS"], "detector": "oracle", "segmenter": p["segmenter"]},
        "split": split["counts"] | {"val_scenes": split["val_scenes"]},
        "eval_max_range_m": p["eval_max_range_m"] or None, "dagster_home": str(home),
    }
    atomic_write_json(out / "label_efficiency.json", doc)
    centerpoint = [r for r in doc["rows"] if "model" not in r]  # the plots are CenterPoint's
    png = label_efficiency_png([r for r in centerpoint if not r.get("variant")])
    atomic_write(out / "label_efficiency.png", lambda tmp: tmp.write_bytes(png))
    images = "\n\n![mAP vs label budget](label_efficiency.png)\n"
    if len(schedules) > 1 or rounds:
        bars = schedule_vs_rounds_png(centerpoint)
        atomic_write(out / "schedules_vs_rounds.png", lambda tmp: tmp.write_bytes(bars))
        images += "\n![longer fine-tuning vs self-training rounds](schedules_vs_rounds.png)\n"
    atomic_write_text(out / "label_efficiency.md", markdown(doc) + images)
    return doc


def _op_config(graph: Any, p: dict[str, Any], seed: int, rounds: int, schedules: list[int], grid: bool) -> dict[str, dict[str, Any]]:
    """Each asset's run config in one model's chain (the preset's schedules; the asset names are the graph's).

    The recipe variants take the stage config they vary: longer fine-tunes and the grid's fine-tunes the
    fine-tune's (their asset multiplies it, or fixes copy-paste), the pasted pre-training the pre-training's."""
    from assets.training_recipes import PASTED_PRETRAINED, copy_paste_finetunes, schedule_name

    stage, n = p["stages"], graph.name
    overrides = p.get("model_stages", {}).get(graph.model, {})  # one model's stage settings on top of `stages`
    stage = {k: {**v, **overrides.get(k, {})} for k, v in stage.items()}
    ops: dict[str, dict[str, Any]] = {
        n("detector_eval"): {"max_range": p["eval_max_range_m"]},
        n("pretrained_detector"): stage["pretrained_detector"], n("finetuned_detector"): stage["finetuned_detector"],
        n("scratch_detector"): stage["scratch_detector"],
    }
    if graph.model == "centerpoint":
        ops["training_split"] = {"seed": seed, "val_fraction": p["val_fraction"]}
    for r in range(1, rounds + 1):
        ops[n("self_trained_detector" if r == 1 else f"self_trained_detector_round_{r}")] = stage["self_trained_detector"]
    for k in schedules[1:]:
        ops[schedule_name(graph.prefix, k)] = stage["finetuned_detector"]
    if grid and graph.model == "centerpoint":
        ops[PASTED_PRETRAINED] = stage["pretrained_detector"]
        ops.update({name: stage["finetuned_detector"] for name in copy_paste_finetunes()})
    return ops


def markdown(doc: dict[str, Any]) -> str:
    """The study's tables: one line per budget, scratch vs pre-trained (vs self-trained); at the smallest
    budget, longer fine-tuning vs self-training with the NDS sub-metrics and the copy-paste 2 x 2; the
    same per further model."""
    lines = [f"Label efficiency ({doc['preset']} preset, seed {doc['seed']}, {doc['seconds']:.0f} s); validation "
             f"frames {doc['split']['val']}; pseudo-labels mAP {doc['pseudo_labels']['mAP']:.3f} "
             f"(2D: {doc['pseudo_labels']['detector']}, masks: {doc['pseudo_labels']['segmenter']}); "
             f"pre-trained zero-shot mAP {doc['zero_shot']['mAP']:.3f}.", ""]
    smallest = min(doc["budgets_pct"])
    for model in doc.get("models", ["centerpoint"]):
        rows = [r for r in doc["rows"] if r.get("model", "centerpoint") == model]
        if model != "centerpoint":
            zero = next((r for r in rows if r["budget_pct"] == 0), None)
            lines += ["", f"{model}" + (f" (pre-trained zero-shot mAP {zero['mAP']:.3f}):" if zero else ":"), ""]
        lines += _budget_table(rows, doc["budgets_pct"], int(doc["rounds"]))
        lines += _schedule_table(rows, smallest) + _copy_paste_table(rows, smallest)
    return "\n".join(lines)


def _budget_table(rows: list[dict[str, Any]], budgets: list[float], rounds: int) -> list[str]:
    head = "| budget | scratch mAP / NDS | pre-trained + fine-tuned mAP / NDS | gain (mAP points) |"
    sep = "|---|---|---|---|"
    if rounds:
        head += "".join(f" self-trained r{r} mAP / NDS |" for r in range(1, rounds + 1))
        sep += "---|" * rounds
    lines = [head, sep]
    by = {(r["budget_pct"], r["init"], r["round"]): r for r in rows if not r.get("variant")}
    for b in sorted(budgets):
        s, f = by.get((b, "scratch", 0)), by.get((b, "pseudo_pretrained", 0))
        cells = [f"{b:g} %", f"{s['mAP']:.3f} / {s['NDS']:.3f}" if s else "", f"{f['mAP']:.3f} / {f['NDS']:.3f}" if f else "",
                 f"{100 * (f['mAP'] - s['mAP']):+.1f}" if s and f else ""]
        for r in range(1, rounds + 1):
            st = by.get((b, "pseudo_pretrained", r))
            cells.append(f"{st['mAP']:.3f} / {st['NDS']:.3f}" if st else "")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _schedule_table(rows: list[dict[str, Any]], budget: float) -> list[str]:
    """Fine-tuned 1x..kx vs 1x + self-training rounds at one budget, with the NDS sub-metrics (the paper's appendix)."""
    from cm3d_pipeline.training.report import schedules_and_rounds

    fine, rounds = schedules_and_rounds(rows, budget)
    if len(fine) + len(rounds) < 2:
        return []
    lines = ["", f"Longer fine-tuning vs self-training ({budget:g} % budget):", "",
             "| model | mAP | NDS | " + " | ".join(TP_ERROR_NAMES) + " |", "|---" * (3 + len(TP_ERROR_NAMES)) + "|"]
    for r in fine + rounds:
        name = f"fine-tuned {r.get('schedule', 1)}x" if r["round"] == 0 else f"fine-tuned 1x + self-training R{r['round']}"
        errors = " | ".join("-" if r.get(k) is None else f"{r[k]:.3f}" for k in TP_ERROR_NAMES)
        lines.append(f"| {name} | {r['mAP']:.3f} | {r['NDS']:.3f} | {errors} |")
    return lines


def _copy_paste_table(rows: list[dict[str, Any]], budget: float) -> list[str]:
    """Copy-paste on/off in pre-training x in fine-tuning at one budget (mAP / NDS), when all four were trained."""
    by = {(r.get("copy_paste_pretrain"), r.get("copy_paste_finetune")): r for r in rows
          if r["budget_pct"] == budget and r["init"] == "pseudo_pretrained" and r["round"] == 0
          and r.get("variant") in (None, "copy_paste") and r.get("schedule", 1) == 1}
    if len(by) < 4:
        return []
    lines = ["", f"Copy-paste ({budget:g} % budget; mAP / NDS):", "",
             "| pre-training | fine-tuning without copy-paste | fine-tuning with copy-paste |", "|---|---|---|"]
    for pre in (False, True):
        cells = [f"{by[(pre, ft)]['mAP']:.3f} / {by[(pre, ft)]['NDS']:.3f}" if (pre, ft) in by else "" for ft in (False, True)]
        lines.append(f"| {'with' if pre else 'without'} copy-paste | " + " | ".join(cells) + " |")
    return lines
