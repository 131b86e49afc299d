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
from cm3d_pipeline.orchestration.quiet import prepare_instance_home
from cm3d_pipeline.training.camera_config import MODEL_KINDS

logger = logging.getLogger(__name__)


def preset_names() -> list[str]:
    return config_codec.preset_names("study_presets")


def load_preset(name: str) -> dict[str, Any]:
    """A study preset (scene counts, world, backends, detector, schedules, evaluation range)."""
    if name not in preset_names():
        raise Cm3dError(f"study preset {name!r} is unknown; available: {', '.join(preset_names())}")
    doc = json.loads(resources.files("cm3d_pipeline.data").joinpath("study_presets").joinpath(f"{name}.json").read_text())
    doc.pop("_doc", None)
    return doc


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="study", required=True, metavar="STUDY")
    p = sub.add_parser("label-efficiency", help="scratch vs pseudo-label pre-training vs self-training at several label budgets",
                       description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, type=Path, help="study folder (logs, labels, Dagster instance, results)")
    p.add_argument("--preset", default="ci", choices=preset_names(),
                   help="ci (<= 15 min on 2 CPU cores, default), full (about an hour), smoke (the tests' one-minute run)")
    p.add_argument("--budgets", help="label budgets in percent of the train frames, comma-separated "
                                     "(default 5,10,20,100: training.split.DEFAULT_BUDGETS_PCT)")
    p.add_argument("--rounds", type=int, default=1, help="self-training rounds (default 1; 0 = none)")
    p.add_argument("--seed", type=int, default=0, help="seeds the world, the split, the sampling and the training (default 0)")
    p.add_argument("--models", default="centerpoint",
                   help=f"model kinds, comma-separated, centerpoint among them ({', '.join(MODEL_KINDS)}; default centerpoint); "
                        "each camera model adds rows with a `model` field and a zero-shot row")
    p.add_argument("--resume", action="store_true",
                   help="continue a stopped study in --out (same preset, budgets, rounds, seed and models): finished stages are "
                        "kept, a stopped training run resumes from its checkpoint")


def parse_models(text: str) -> list[str]:
    """The `--models` list: known kinds, no repeats, CenterPoint among them (it owns the split and the
    LiDAR checkpoint BEVFusion starts from), CenterPoint first.

    Raises:
        Cm3dError: naming `--models` and the bad entry.
    """
    models = [m.strip() for m in text.split(",") if m.strip()]
    unknown = [m for m in models if m not in MODEL_KINDS]
    if unknown:
        raise Cm3dError(f"--models: unknown model {unknown[0]!r}; available: {', '.join(MODEL_KINDS)}")
    if len(set(models)) != len(models):
        raise Cm3dError(f"--models: {text!r} names a model twice")
    if "centerpoint" not in models:
        raise Cm3dError(f"--models {text!r} must include centerpoint: its chain makes the split and the LiDAR "
                        "checkpoint the camera models are compared on and start from")
    return ["centerpoint"] + [m for m in models if m != "centerpoint"]


def run(args: argparse.Namespace) -> int:
    budgets = [float(b) for b in args.budgets.split(",") if b.strip()] if args.budgets else None
    if args.rounds < 0:
        raise Cm3dError(f"--rounds must be >= 0, got {args.rounds}")
    models = parse_models(args.models)
    doc = run_label_efficiency(args.out, preset=args.preset, budgets=budgets, rounds=args.rounds, seed=args.seed,
                               resume=args.resume, models=models)
    print(markdown(doc))
    print(f"written: {args.out / 'label_efficiency.json'}, {args.out / 'label_efficiency.md'}")
    return 0


STATE_NAME = "study.json"
_PARAM_DEFAULTS = {"models": ["centerpoint"]}  # a study.json written before the option has its default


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


def run_label_efficiency(out_dir: str | Path, *, preset: str = "ci", budgets: list[float] | None = None, rounds: int = 1,
                         seed: int = 0, resume: bool = False, models: list[str] | None = None) -> dict[str, Any]:
    """Run the study into `out_dir` and return the JSON document.

    `models` (default ["centerpoint"]; see parse_models): after CenterPoint's chain, each camera
    model's chain, whose rows carry `model` and include its zero-shot row (budget_pct 0).

    Without `resume` the folder's logs, labels and Dagster instance are regenerated; with it, the
    steps `<out>/study.json` records as done are kept and the training chain skips what is materialized.
    """
    import dagster as dg

    from assets.training import build_training_graph
    from cm3d_pipeline.labelstore import LabelStore
    from cm3d_pipeline.orchestration.local_runs import StageRunResult, run_scenes, run_training_chain
    from cm3d_pipeline.synth import SynthConfig, generate_scenes
    from cm3d_pipeline.training.report import label_efficiency_png
    from cm3d_pipeline.training.split import DEFAULT_BUDGETS_PCT, budget_name
    from resources.models import ORACLE_ERRORS, Detector2D, Segmenter
    from resources.training import DetectorTraining

    p = load_preset(preset)
    models = parse_models(",".join(models or ["centerpoint"]))
    budgets = budgets or list(DEFAULT_BUDGETS_PCT)
    started = time.perf_counter()
    out = Path(out_dir).expanduser().resolve()
    log_dir, label_dir, home = out / "logs", out / "labels", out / "dagster"
    state = _study_state(out, {"preset": preset, "budgets_pct": budgets, "rounds": rounds, "seed": seed, "models": models}, resume)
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
    lidar = build_training_graph(names, rounds=rounds)
    graphs = [lidar] + [build_training_graph(names, rounds=rounds, model=m, lidar=lidar) for m in models[1:]]
    training = DetectorTraining.from_overrides(p["training_preset"], {**p["training_overrides"], "optim.seed": seed})

    def stage_done(run: StageRunResult) -> None:
        done(run.job_name + (f"[{run.partition}]" if run.partition else ""), run.seconds)

    for graph in graphs:  # CenterPoint first: the others read its split (and BEVFusion its pretrained_detector)
        run_training_chain(instance, log_dir, label_dir, graph, resources={"detector_training": training},
                           op_config=_op_config(graph, p, seed, rounds), log_level="WARNING", skip_materialized=resume,
                           on_run=stage_done)
    timings["training"] = sum(v for k, v in timings.items() if k not in ("generate", "labeling", "training"))
    evaluation = store.read("detector_eval")
    split = store.read("training_split")
    row_keys = ("budget_pct", "init", "round", "mAP", "NDS", "model", "asset", "checkpoint_sha256", "per_class_AP")
    rows = [{k: row[k] for k in row_keys if k in row} for row in evaluation["rows"]]
    for graph in graphs[1:]:  # a camera model's rows carry `model`, its zero-shot row is budget 0
        other = store.read(graph.name("detector_eval"))
        rows += [{k: row[k] for k in row_keys if k in row} for row in other["rows"] + [other["zero_shot"]]]
    doc = {
        "rows": rows,
        "zero_shot": {k: evaluation["zero_shot"][k] for k in ("mAP", "NDS", "asset")},
        "preset": preset, "seed": seed, "budgets_pct": budgets, "rounds": rounds, "models": models,
        "seconds": elapsed_before + time.perf_counter() - started, "stage_seconds": timings, "resumed": resume,
        "pseudo_labels": {"mAP": pseudo["mAP"], "NDS": pseudo["NDS"], "detector": "oracle", "segmenter": p["segmenter"]},
        "split": split["counts"] | {"val_scenes": split["val_scenes"]},
        "eval_max_range_m": p["eval_max_range_m"] or None, "dagster_home": str(home),
    }
    atomic_write_json(out / "label_efficiency.json", doc)
    png = label_efficiency_png([r for r in doc["rows"] if "model" not in r])  # the plot is CenterPoint's
    atomic_write(out / "label_efficiency.png", lambda tmp: tmp.write_bytes(png))
    atomic_write_text(out / "label_efficiency.md", markdown(doc) + "\n\n![mAP vs label budget](label_efficiency.png)\n")
    return doc


def _op_config(graph: Any, p: dict[str, Any], seed: int, rounds: int) -> dict[str, dict[str, Any]]:
    """Each asset's run config in one model's chain (the preset's schedules; the asset names are the graph's)."""
    stage, n = p["stages"], graph.name
    ops: dict[str, dict[str, Any]] = {
        n("detector_eval"): {"max_range": p["eval_max_range_m"]},
        n("pretrained_detector"): stage["pretrained_detector"], n("finetuned_detector"): stage["finetuned_detector"],
        n("scratch_detector"): stage["scratch_detector"],
    }
    if graph.model == "centerpoint":
        ops["training_split"] = {"seed": seed, "val_fraction": p["val_fraction"]}
    for r in range(1, rounds + 1):
        ops[n("self_trained_detector" if r == 1 else f"self_trained_detector_round_{r}")] = stage["self_trained_detector"]
    return ops


def markdown(doc: dict[str, Any]) -> str:
    """The study's table: one line per budget, scratch vs pre-trained (vs self-trained); one table per further model."""
    lines = [f"Label efficiency ({doc['preset']} preset, seed {doc['seed']}, {doc['seconds']:.0f} s); validation "
             f"frames {doc['split']['val']}; pseudo-labels mAP {doc['pseudo_labels']['mAP']:.3f} "
             f"(2D: {doc['pseudo_labels']['detector']}, masks: {doc['pseudo_labels']['segmenter']}); "
             f"pre-trained zero-shot mAP {doc['zero_shot']['mAP']:.3f}.", ""]
    lines += _budget_table([r for r in doc["rows"] if "model" not in r], doc["budgets_pct"], int(doc["rounds"]))
    for model in doc.get("models", ["centerpoint"])[1:]:
        rows = [r for r in doc["rows"] if r.get("model") == model]
        zero = next((r for r in rows if r["budget_pct"] == 0), None)
        lines += ["", f"{model}" + (f" (pre-trained zero-shot mAP {zero['mAP']:.3f}):" if zero else ":"), ""]
        lines += _budget_table(rows, doc["budgets_pct"], int(doc["rounds"]))
    return "\n".join(lines)


def _budget_table(rows: list[dict[str, Any]], budgets: list[float], rounds: int) -> list[str]:
    head = "| budget | scratch mAP / NDS | pre-trained + fine-tuned mAP / NDS | gain (mAP points) |"
    sep = "|---|---|---|---|"
    if rounds:
        head += "".join(f" self-trained r{r} mAP / NDS |" for r in range(1, rounds + 1))
        sep += "---|" * rounds
    lines = [head, sep]
    by = {(r["budget_pct"], r["init"], r["round"]): r for r in rows}
    for b in sorted(budgets):
        s, f = by.get((b, "scratch", 0)), by.get((b, "pseudo_pretrained", 0))
        cells = [f"{b:g} %", f"{s['mAP']:.3f} / {s['NDS']:.3f}" if s else "", f"{f['mAP']:.3f} / {f['NDS']:.3f}" if f else "",
                 f"{100 * (f['mAP'] - s['mAP']):+.1f}" if s and f else ""]
        for r in range(1, rounds + 1):
            st = by.get((b, "pseudo_pretrained", r))
            cells.append(f"{st['mAP']:.3f} / {st['NDS']:.3f}" if st else "")
        lines.append("| " + " | ".join(cells) + " |")
    return lines
