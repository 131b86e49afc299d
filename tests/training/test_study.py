"""`cm3d study label-efficiency`: the smoke preset in the default run, the ci preset on demand."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cm3d_pipeline.commands import cli

pytestmark = pytest.mark.slow  # whole DAG runs or subprocesses (pyproject: markers)


def _rows(doc: dict) -> dict:
    """The main table's rows (not the recipe variants) by (budget, init, round)."""
    return {(r["budget_pct"], r["init"], r["round"]): r for r in doc["rows"] if not r["variant"]}


def _variants(doc: dict) -> dict:
    return {r["asset"]: r for r in doc["rows"] if r["variant"]}


class _Stopped(Exception):
    pass


def test_smoke_study_stopped_and_resumed_writes_the_table_through_dagster(tmp_path: Path, monkeypatch, capsys) -> None:
    """The study stops after its first fine-tuning run; --resume keeps what was done and finishes the table, with
    every row kind of the smoke preset: budgets, two self-training rounds, the 2x fine-tune, the copy-paste grid."""
    import dagster as dg

    from cm3d_pipeline.labelstore import LabelStore
    from cm3d_pipeline.orchestration import local_runs

    out = tmp_path / "study"
    argv = ["study", "label-efficiency", "--out", str(out), "--preset", "smoke", "--budgets", "50,100"]
    assert cli.main(argv + ["--resume"]) == 2
    assert "nothing to resume" in capsys.readouterr().err
    chain = local_runs.run_training_chain

    def stopping_chain(*args, on_run, **kwargs):
        def stop_after_first_finetune(run):
            on_run(run)
            if run.job_name == "finetune_job":
                raise _Stopped(run.partition)
        return chain(*args, on_run=stop_after_first_finetune, **kwargs)

    monkeypatch.setattr(local_runs, "run_training_chain", stopping_chain)
    with pytest.raises(_Stopped):
        cli.main(argv)
    monkeypatch.setattr(local_runs, "run_training_chain", chain)
    state = json.loads((out / "study.json").read_text())
    assert set(state["completed"]) == {"generate", "labeling", "training_job", "finetune_job[50pct]"}
    assert not (out / "label_efficiency.json").exists()
    capsys.readouterr()
    assert cli.main(argv + ["--resume", "--seed", "3"]) == 2
    assert "has seed 0, not 3" in capsys.readouterr().err

    monkeypatch.setattr("cm3d_pipeline.synth.generate_scenes", lambda *a, **k: pytest.fail("resume regenerated the logs"))
    assert cli.main(argv + ["--resume"]) == 0
    doc = json.loads((out / "label_efficiency.json").read_text())
    assert doc["preset"] == "smoke" and doc["budgets_pct"] == [50.0, 100.0] and doc["rounds"] == 2 and doc["resumed"]
    assert doc["schedules"] == [1, 2] and doc["copy_paste_grid"] is True
    assert doc["seconds"] >= state["elapsed_s"] and doc["stage_seconds"]["labeling"] == state["stage_seconds"]["labeling"]
    instance = dg.DagsterInstance.from_config(str(out / "dagster"))
    stage_runs = [r.tags.get("cm3d/stage") for r in instance.get_runs() if "cm3d/stage" in r.tags]
    assert sorted(stage_runs) == sorted(["training_job", "finetune_job", "finetune_job", "recipe_variants_job",
                                         "self_training_labels_job", "self_train_job", "self_training_labels_job_round_2",
                                         "self_train_job_round_2", "detector_eval_job"])  # nothing done twice
    rows = _rows(doc)
    assert set(rows) == {(50.0, "scratch", 0), (50.0, "pseudo_pretrained", 0), (100.0, "scratch", 0),
                         (100.0, "pseudo_pretrained", 0), (50.0, "pseudo_pretrained", 1), (50.0, "pseudo_pretrained", 2)}
    fields = {"budget_pct", "init", "round", "mAP", "NDS", "mATE", "mASE", "mAOE", "mAVE", "mAAE", "schedule",
              "copy_paste_pretrain", "copy_paste_finetune", "asset"}
    assert all(set(r) >= fields for r in doc["rows"])
    assert rows[(50.0, "scratch", 0)]["copy_paste_pretrain"] is None and rows[(50.0, "scratch", 0)]["copy_paste_finetune"]
    assert rows[(50.0, "pseudo_pretrained", 2)]["copy_paste_finetune"] is False  # students train without pasting
    # the recipe variants at the smallest budget: the 2x fine-tune and the copy-paste grid's three other corners
    variants = _variants(doc)
    assert {(r["asset"], r["schedule"], r["copy_paste_pretrain"], r["copy_paste_finetune"]) for r in variants.values()} == {
        ("finetuned_detector_2x", 2, False, True), ("finetuned_detector_paste_off", 1, False, False),
        ("pasted_finetuned_detector", 1, True, True), ("pasted_finetuned_detector_paste_off", 1, True, False)}
    assert all(r["budget_pct"] == 50.0 and r["init"] == "pseudo_pretrained" and r["round"] == 0 for r in variants.values())
    main = rows[(50.0, "pseudo_pretrained", 0)]
    assert (main["schedule"], main["copy_paste_pretrain"], main["copy_paste_finetune"]) == (1, False, True)
    assert doc["pseudo_labels"]["detector"] == "oracle" and doc["split"]["val"] == 3
    md = (out / "label_efficiency.md").read_text()
    assert "| 50 % |" in md and "label_efficiency.png" in md and (out / "label_efficiency.png").stat().st_size > 1000
    assert "| fine-tuned 2x |" in md and "| fine-tuned 1x + self-training R2 |" in md and "| with copy-paste |" in md
    assert (out / "schedules_vs_rounds.png").stat().st_size > 1000
    # the 2x fine-tune trained twice the fine-tune's steps from the same init; the pasted pre-training pasted
    store = LabelStore(out / "labels")
    once, twice = store.read("finetuned_detector", "50pct"), store.read("finetuned_detector_2x")
    assert twice["config"]["optim"]["epochs"] == 2 * once["config"]["optim"]["epochs"]
    assert twice["init"]["sha256"] == once["init"]["sha256"] == store.read("pretrained_detector")["sha256"]
    pasted = store.read("pasted_pretrained_detector")
    assert pasted["config"]["augment"]["copy_paste"] and not store.read("pretrained_detector")["config"]["augment"]["copy_paste"]
    assert store.read("pasted_finetuned_detector_paste_off")["init"]["sha256"] == pasted["sha256"]
    # the runs are in the study's own Dagster instance, as a user would find them
    assert (out / "dagster").is_dir() and (out / "labels" / "_models" / "pretrained_detector" / "checkpoints").is_dir()


def test_unknown_or_incomplete_models_fail_before_generation(tmp_path: Path, monkeypatch, capsys) -> None:
    monkeypatch.setattr("cm3d_pipeline.synth.generate_scenes", lambda *a, **k: pytest.fail("generated before checking --models"))
    out = tmp_path / "study"
    for models, message in (("centerpoint,foo", "--models: unknown model 'foo'"), ("bevfusion", "must include centerpoint"),
                            ("centerpoint,centerpoint", "names a model twice")):
        assert cli.main(["study", "label-efficiency", "--out", str(out), "--preset", "smoke", "--models", models]) == 2
        assert message in capsys.readouterr().err
    assert not out.exists()


def test_a_presets_model_stages_set_that_models_chain_alone_and_name_only_known_things() -> None:
    """`model_stages` in a study preset: the ci preset's camera-only student pre-trains longer and
    fine-tunes at a lower rate; the other chains keep the preset's stages; typos are refused."""
    from assets.training import build_training_graph
    from cm3d_pipeline.commands import study
    from cm3d_pipeline.errors import Cm3dError

    p = study.load_preset("ci")
    lidar = build_training_graph(("5pct",), rounds=1)
    configs = {m: study._op_config(build_training_graph(("5pct",), rounds=1, model=m, lidar=lidar) if m != "centerpoint" else lidar,
                                   p, 0, 1, [1], False) for m in ("centerpoint", "bevfusion", "bevfusion-c")}
    camera = configs["bevfusion-c"]
    assert camera["bevfusion_c_pretrained_detector"] == {"epochs": 80}
    assert camera["bevfusion_c_finetuned_detector"] == {**p["stages"]["finetuned_detector"], "lr_max": 1e-4}
    assert camera["bevfusion_c_scratch_detector"] == p["stages"]["scratch_detector"]  # scratch keeps its rate
    assert configs["bevfusion"]["bevfusion_pretrained_detector"] == configs["centerpoint"]["pretrained_detector"] == {"epochs": 20}
    for bad, message in (({"bevfusion_c": {}}, "unknown model 'bevfusion_c'"),
                         ({"bevfusion-c": {"finetune": {}}}, "unknown stage 'finetune'")):
        with pytest.raises(Cm3dError, match=message):
            study.check_model_stages({**p, "model_stages": bad}, "mine")
    for name in study.preset_names():  # every shipped preset passes
        study.load_preset(name)


@pytest.mark.parametrize("option, value, message", [
    ("--schedules", "2,3", "starting at 1"), ("--schedules", "1,2,2", "ascending"), ("--schedules", "1,x", "whole multiples"),
    ("--budgets", "5,5", "each budget once"), ("--budgets", "0,10", "in (0, 100]"), ("--budgets", "5,150", "in (0, 100]"),
    ("--rounds", "-1", "--rounds must be >= 0"),
])
def test_bad_study_options_fail_before_generation_naming_the_option(tmp_path: Path, monkeypatch, capsys, option: str,
                                                                   value: str, message: str) -> None:
    monkeypatch.setattr("cm3d_pipeline.synth.generate_scenes", lambda *a, **k: pytest.fail(f"generated before checking {option}"))
    out = tmp_path / "study"
    assert cli.main(["study", "label-efficiency", "--out", str(out), "--preset", "smoke", option, value]) == 2
    err = capsys.readouterr().err
    assert option in err and message in err
    assert not out.exists()


def test_smoke_study_with_camera_models_adds_their_rows_and_lineage(tmp_path: Path, capsys) -> None:
    """--models: a camera model's chain on CenterPoint's split; rows with `model`, its zero-shot row, its lineage.

    (BEVFusion-C's graph is the same factory without the init edge: test_dagster_training checks its shape.)"""
    from cm3d_pipeline.labelstore import LabelStore

    out = tmp_path / "study"
    argv = ["study", "label-efficiency", "--out", str(out), "--preset", "smoke", "--budgets", "100", "--rounds", "0",
            "--schedules", "1", "--no-copy-paste-grid", "--models", "bevfusion,centerpoint"]
    assert cli.main(argv) == 0
    doc = json.loads((out / "label_efficiency.json").read_text())
    assert doc["models"] == ["centerpoint", "bevfusion"]  # centerpoint first: it owns the split
    keys = {(r.get("model", "centerpoint"), r["budget_pct"], r["init"]) for r in doc["rows"]}
    assert keys == {("centerpoint", 100.0, "scratch"), ("centerpoint", 100.0, "pseudo_pretrained"),
                    ("bevfusion", 100.0, "scratch"), ("bevfusion", 100.0, "pseudo_pretrained"), ("bevfusion", 0.0, "pseudo_pretrained")}
    assert not any("model" in r for r in doc["rows"] if r["asset"] in ("scratch_detector[100pct]", "finetuned_detector[100pct]"))
    assert {r["asset"] for r in doc["rows"] if r["budget_pct"] == 0} == {"bevfusion_pretrained_detector"}
    assert doc["zero_shot"]["asset"] == "pretrained_detector"
    md = (out / "label_efficiency.md").read_text()
    assert "\nbevfusion (pre-trained zero-shot mAP" in md
    # lineage: BEVFusion started from CenterPoint's pretrained_detector, on the same split
    store = LabelStore(out / "labels")
    lidar, fusion = store.read("pretrained_detector"), store.read("bevfusion_pretrained_detector")
    assert (lidar["model"], fusion["model"]) == ("centerpoint", "bevfusion") and fusion["frames"] == lidar["frames"]
    assert fusion["init"]["sha256"] == lidar["sha256"] and fusion["init"]["checkpoint"] == lidar["checkpoint"]
    assert fusion["init"]["asset"] == "pretrained_detector" and fusion["init"]["model"] == "centerpoint"
    assert store.read("bevfusion_scratch_detector", "100pct")["init"] is None
    assert store.read("bevfusion_finetuned_detector", "100pct")["init"]["sha256"] == fusion["sha256"]
    import dagster as dg
    instance = dg.DagsterInstance.from_config(str(out / "dagster"))
    meta = instance.get_latest_materialization_event(dg.AssetKey("bevfusion_pretrained_detector")).asset_materialization.metadata
    assert meta["init_asset"].value == "pretrained_detector" and meta["init_sha256"].value == lidar["sha256"]
    assert meta["init_checkpoint"].value == lidar["checkpoint"] and meta["model"].value == "bevfusion"
    capsys.readouterr()
    assert cli.main(argv[:-1] + ["centerpoint", "--resume"]) == 2  # --models is one of the options a resume must repeat
    assert "has models ['centerpoint', 'bevfusion'], not ['centerpoint']" in capsys.readouterr().err


@pytest.mark.study
@pytest.mark.parametrize("seed", [0, 1])
def test_ci_study_pretraining_beats_scratch_at_the_smallest_budget(tmp_path: Path, seed: int) -> None:
    out = tmp_path / "study"
    assert cli.main(["study", "label-efficiency", "--out", str(out), "--preset", "ci", "--seed", str(seed)]) == 0
    doc = json.loads((out / "label_efficiency.json").read_text())
    rows = _rows(doc)
    # history (torch 2.13 CPU, 2 cores): seed 0 +15.2 points (645 s), seed 1 +24.2 points (608 s); 2026-12-24: seed 0 +18.4
    assert rows[(5.0, "pseudo_pretrained", 0)]["mAP"] - rows[(5.0, "scratch", 0)]["mAP"] >= 0.05
    # self-training round 1 is not worse than the fine-tune it starts from (issue 26), and the 2x row is there to compare
    assert rows[(5.0, "pseudo_pretrained", 1)]["mAP"] >= rows[(5.0, "pseudo_pretrained", 0)]["mAP"]
    assert _variants(doc)["finetuned_detector_2x"]["schedule"] == 2
    assert doc["seconds"] < 1200
