"""The training DAG through Dagster: the chain, lineage, staleness, the chain sensor and bad input.

One module-scoped world: 3 synthetic scenes x 3 keyframes labeled by the labeling DAG (oracle 2D
boxes, box masks), then the training chain with one-epoch schedules on a 25 m grid.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import dagster as dg
import pytest

from assets.training import CHAIN_TAG, build_training_graph, training_chain_sensor
from assets.training_recipes import Recipes
from cm3d_pipeline.orchestration import definitions as d
from tests.dagster_internals import StaleStatus, stale_status
from cm3d_pipeline.labelstore import LabelStore
from cm3d_pipeline.orchestration.local_runs import run_scenes, run_training_chain
from cm3d_pipeline.synth import SynthConfig, generate_scenes
from cm3d_pipeline.training.checkpoint import read_checkpoint
from resources.models import Detector2D, Segmenter
from resources.training import DetectorTraining

pytestmark = pytest.mark.slow  # whole DAG runs or subprocesses (pyproject: markers)

BUDGETS = ("20pct", "100pct")
SMALL = {"grid.point_range_m": [-25.6, -25.6, -5, 25.6, 25.6, 3], "optim.batch_size": 1}
OPS = {"training_split": {"seed": 1, "val_scenes": ["synth-0002"]}, "pretrained_detector": {"epochs": 1},
       "finetuned_detector": {"epochs": 1}, "scratch_detector": {"epochs": 1}, "self_trained_detector": {"epochs": 1},
       "detector_eval": {"max_range": 25.0}}


def _training() -> DetectorTraining:
    return DetectorTraining.from_overrides("tiny", SMALL)


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict:
    root = tmp_path_factory.mktemp("dagtrain")
    cfg = SynthConfig().with_overrides(num_keyframes=3, image_width=160, image_height=90)
    generate_scenes(root / "logs", 3, seed=7, config=cfg)
    (root / "dagster").mkdir()
    (root / "dagster" / "dagster.yaml").touch()
    instance = dg.DagsterInstance.from_config(str(root / "dagster"))
    models = {"detector": Detector2D(backend="oracle", oracle_noise=0.05, oracle_miss_rate=0.1, oracle_min_lidar_points=5),
              "segmenter": Segmenter(backend="box")}
    run_scenes(instance, root / "logs", root / "labels", resources=models, log_level="WARNING")
    graph = build_training_graph(BUDGETS, rounds=1)
    runs = run_training_chain(instance, root / "logs", root / "labels", graph, resources={"detector_training": _training()},
                              op_config=OPS, log_level="WARNING")
    return {"root": root, "instance": instance, "graph": graph, "runs": runs, "store": LabelStore(root / "labels")}


def test_the_chain_runs_every_stage_in_order_and_evaluates_every_model(world: dict) -> None:
    jobs = [(r.job_name, r.partition) for r in world["runs"]]
    assert jobs == [("training_job", None), ("finetune_job", "20pct"), ("finetune_job", "100pct"),
                    ("self_training_labels_job", None), ("self_train_job", None), ("detector_eval_job", None)]
    ev = world["store"].read("detector_eval")
    rows = {(r["budget_pct"], r["init"], r["round"]) for r in ev["rows"]}
    assert rows == {(20.0, "scratch", 0), (20.0, "pseudo_pretrained", 0), (100.0, "scratch", 0),
                    (100.0, "pseudo_pretrained", 0), (20.0, "pseudo_pretrained", 1)}
    assert all(0 <= r["mAP"] <= 1 for r in ev["rows"]) and ev["val_frames"] == 3
    split = world["store"].read("training_split")
    assert split["val_scenes"] == ["synth-0002"] and split["counts"] == {"train": 6, "val": 3, "20pct": 1, "100pct": 6}


def test_lineage_init_hashes_frames_and_teacher(world: dict) -> None:
    store: LabelStore = world["store"]
    pre = store.read("pretrained_detector")
    fine = {b: store.read("finetuned_detector", b) for b in BUDGETS}
    scratch = store.read("scratch_detector", "20pct")
    assert fine["20pct"]["init"]["sha256"] == pre["sha256"] and scratch["init"] is None
    # the published checkpoint is the content its hash names, and it records the same init
    ckpt = read_checkpoint(fine["20pct"]["checkpoint"])
    assert ckpt["init"]["sha256"] == pre["sha256"]
    assert Path(fine["20pct"]["checkpoint"]).name == f"{fine['20pct']['sha256']}.pt"
    split = store.read("training_split")
    assert fine["20pct"]["frames"] == split["labelled"]["20pct"] and pre["frames"] == split["train_frames"]
    assert pre["targets"]["asset"] == "fused_pseudo_labels" and fine["20pct"]["targets"]["asset"] == "ground_truth_boxes"
    # predictions name their teacher; labelled and val frames get none
    labelled = [(s, i) for s, idx in split["labelled"]["20pct"].items() for i in idx]
    sources = set()
    for scene in ("synth-0000", "synth-0001"):
        for key in store.frames("detector_predictions", scene):
            assert (scene, int(key)) not in labelled
            sources |= set(store.read("detector_predictions", scene, key).column("source").to_pylist())
    assert sources <= {f"centerpoint@{fine['20pct']['sha256'][:12]}"}
    assert store.frames("detector_predictions", "synth-0002") == []
    # a labelled frame's self-training labels are its ground truth
    scene, idx = labelled[0]
    key = f"{idx:03d}"
    assert store.read("self_training_labels", scene, key).equals(store.read("ground_truth_boxes", scene, key))
    st = store.read("self_trained_detector")
    # the student starts from its teacher, the fine-tuned model of the self-training budget
    assert st["init"]["sha256"] == fine["20pct"]["sha256"] != pre["sha256"] and st["targets"]["asset"] == "self_training_labels"
    assert st["init"]["asset"] == "finetuned_detector" and st["init"]["partition"] == "20pct"


def test_changed_pseudo_labels_of_one_frame_mark_everything_below_stale(world: dict, tmp_path: Path) -> None:
    """Dagster marks a direct dependant stale; re-training moves the mark one level down each time."""
    root = tmp_path / "w"
    shutil.copytree(world["root"], root)
    instance = dg.DagsterInstance.from_config(str(root / "dagster"))
    graph = world["graph"]
    assets = d.LABELING_ASSETS + graph.assets

    def status(name: str, partition: str | None = None) -> StaleStatus:
        return stale_status(instance, assets, dg.AssetKey(name), partition)

    assert status("pretrained_detector") == StaleStatus.FRESH and status("finetuned_detector", "20pct") == StaleStatus.FRESH
    # re-label one frame: one box fewer, a new materialization with a new data version
    store = LabelStore(root / "labels")
    table = store.read("fused_pseudo_labels", "synth-0000", "001")
    store.write("fused_pseudo_labels", table.slice(1), "synth-0000", "001")
    pk = dg.MultiPartitionKey({"scene": "synth-0000", "frame": "001"})
    instance.report_runless_asset_event(dg.AssetMaterialization(
        "fused_pseudo_labels", partition=str(pk), tags={"dagster/data_version": "relabelled"}))
    assert status("pretrained_detector") == StaleStatus.STALE
    assert status("scratch_detector", "20pct") == StaleStatus.FRESH  # never saw pseudo-labels
    assert status("training_split") == StaleStatus.FRESH
    # re-train the stale model: its checkpoint (the data version) changes, and its dependants go stale
    old = store.read("pretrained_detector")["sha256"]
    res = {**d.build_resources(str(root / "logs"), str(root / "labels")), "detector_training": _training()}
    dg.materialize(assets, selection=[graph.stages[0].assets[1]], instance=instance, resources=res,
                   run_config={"ops": {"pretrained_detector": {"config": OPS["pretrained_detector"]}}})
    assert store.read("pretrained_detector")["sha256"] != old
    for name, partition in (("finetuned_detector", "20pct"), ("finetuned_detector", "100pct"), ("detector_eval", None)):
        assert status(name, partition) == StaleStatus.STALE, name
    assert status("scratch_detector", "100pct") == StaleStatus.FRESH
    assert status("self_trained_detector") == StaleStatus.FRESH  # it starts from its teacher: stale once the teacher re-trains


def test_chain_sensor_requests_the_next_stage(world: dict) -> None:
    instance, graph = world["instance"], world["graph"]
    sensor = training_chain_sensor(graph)
    defs = d.build_definitions(graph, resources={**d.build_resources(str(world["root"] / "logs"), str(world["root"] / "labels")),
                                                 "detector_training": _training()})
    first = instance.get_run_by_id(world["runs"][0].run_id)
    # a training_job run starts the chain: one fine-tuning run per budget, tagged with the chain
    ctx = dg.build_run_status_sensor_context(sensor_name=sensor.name, dagster_event=_success_event(instance, first), dagster_instance=instance,
                                             dagster_run=first._replace(job_name="training_job"), repository_def=defs.get_repository_def())
    requests = sensor(ctx)
    assert [(r.job_name, r.partition_key) for r in requests] == [("finetune_job", b) for b in BUDGETS]
    assert all(r.tags[CHAIN_TAG] == first.run_id for r in requests)
    # a run outside any chain starts nothing
    lone = instance.get_run_by_id(world["runs"][4].run_id).with_tags({})
    ctx = dg.build_run_status_sensor_context(sensor_name=sensor.name, dagster_event=_success_event(instance, lone),
                                             dagster_instance=instance, dagster_run=lone._replace(job_name="self_train_job"),
                                             repository_def=defs.get_repository_def())
    assert isinstance(sensor(ctx), dg.SkipReason)


def _success_event(instance: dg.DagsterInstance, run: dg.DagsterRun) -> dg.DagsterEvent:
    records = instance.get_records_for_run(run.run_id, of_type=dg.DagsterEventType.RUN_SUCCESS).records
    return records[-1].event_log_entry.dagster_event


def test_bad_splits_and_missing_labels_fail_before_training(world: dict, tmp_path: Path) -> None:
    root = tmp_path / "w"
    shutil.copytree(world["root"], root)
    before = LabelStore(root / "labels").read("pretrained_detector")["sha256"]
    instance = dg.DagsterInstance.from_config(str(root / "dagster"))
    chain = {"resources": {"detector_training": _training()}, "log_level": "WARNING"}
    with pytest.raises(Exception, match=r"no validation scene"):
        run_training_chain(instance, root / "logs", root / "labels", build_training_graph(BUDGETS),
                           op_config={**OPS, "training_split": {"val_fraction": 0.0}}, **chain)
    with pytest.raises(Exception, match=r"budget 1pct labels 0 of the 6 train frames"):
        run_training_chain(instance, root / "logs", root / "labels", build_training_graph(("1pct", "100pct")), op_config=OPS, **chain)
    (root / "labels" / "fused_pseudo_labels" / "synth-0001" / "002.parquet").unlink()
    with pytest.raises(Exception, match=r"'fused_pseudo_labels': 1 of the 6 frames have no stored boxes \(synth-0001/002\)"):
        run_training_chain(instance, root / "logs", root / "labels", build_training_graph(BUDGETS), op_config=OPS, **chain)
    assert LabelStore(root / "labels").read("pretrained_detector")["sha256"] == before  # nothing was replaced


def test_camera_model_graphs_are_siblings_on_the_centerpoint_split() -> None:
    """Prefixed assets and jobs; BEVFusion's pre-training reads CenterPoint's pretrained_detector, BEVFusion-C's does not."""
    lidar = build_training_graph(BUDGETS, rounds=1)
    fusion = build_training_graph(BUDGETS, rounds=1, model="bevfusion", lidar=lidar)
    camera = build_training_graph(BUDGETS, rounds=1, model="bevfusion-c", lidar=lidar)
    assert [a.key.path[-1] for a in camera.assets] == [
        "bevfusion_c_pretrained_detector", "bevfusion_c_finetuned_detector", "bevfusion_c_scratch_detector",
        "bevfusion_c_detector_predictions", "bevfusion_c_self_training_labels", "bevfusion_c_self_trained_detector",
        "bevfusion_c_detector_eval"]
    assert [s.job_name for s in fusion.stages][:2] == ["bevfusion_training_job", "bevfusion_finetune_job"]

    def inputs(graph, name: str) -> set[str]:
        asset = next(a for a in graph.assets if a.key.path[-1] == name)
        return {k.path[-1] for k in asset.keys_by_input_name.values()} - {"fused_pseudo_labels", "ground_truth_boxes"}  # deps

    assert inputs(fusion, "bevfusion_pretrained_detector") == {"training_split", "pretrained_detector"}
    assert inputs(camera, "bevfusion_c_pretrained_detector") == {"training_split"}
    assert inputs(camera, "bevfusion_c_finetuned_detector") == {"training_split", "bevfusion_c_pretrained_detector"}
    assert "training_split" not in {a.key.path[-1] for a in fusion.assets} and fusion.upstream == lidar.assets
    with pytest.raises(ValueError, match="needs the centerpoint graph"):
        build_training_graph(BUDGETS, model="bevfusion")
    with pytest.raises(ValueError, match="not among the centerpoint graph"):
        build_training_graph(("5pct",), model="bevfusion-c", lidar=lidar)


def test_recipe_variants_are_assets_of_the_self_training_budget_in_their_own_stage() -> None:
    """Schedules and the copy-paste grid add unpartitioned assets, run after fine-tuning and read by detector_eval."""
    graph = build_training_graph(BUDGETS, rounds=1, recipes=Recipes((1, 2, 4), copy_paste_grid=True))
    stage = next(s for s in graph.stages if s.job_name == "recipe_variants_job")
    names = {a.key.path[-1] for a in stage.assets}
    assert names == {"finetuned_detector_2x", "finetuned_detector_4x", "pasted_pretrained_detector", "finetuned_detector_paste_off",
                     "pasted_finetuned_detector", "pasted_finetuned_detector_paste_off"}
    jobs = [s.job_name for s in graph.stages]
    assert jobs.index("finetune_job") < jobs.index("recipe_variants_job") < jobs.index("detector_eval_job")
    assert all(a.partitions_def is None for a in stage.assets)
    by_name = {a.key.path[-1]: a for a in graph.assets}
    inputs = {k.path[-1] for k in by_name["pasted_finetuned_detector_paste_off"].keys_by_input_name.values()}
    assert inputs == {"training_split", "pasted_pretrained_detector", "ground_truth_boxes"}
    deps = {k.path[-1] for k in by_name["detector_eval"].dependency_keys}
    assert names - {"pasted_pretrained_detector"} <= deps
    assert build_training_graph(BUDGETS).stages[2].job_name != "recipe_variants_job"  # none by default
    lidar = build_training_graph(BUDGETS)
    fusion = build_training_graph(BUDGETS, model="bevfusion", lidar=lidar, recipes=Recipes((1, 3)))
    assert "bevfusion_finetuned_detector_3x" in {a.key.path[-1] for a in fusion.assets}
    with pytest.raises(ValueError, match="camera models train without copy-paste"):
        build_training_graph(BUDGETS, model="bevfusion", lidar=lidar, recipes=Recipes(copy_paste_grid=True))
    for bad in ((2, 3), (1, 1), (1, 2.5), ()):
        with pytest.raises(ValueError, match="starting at 1"):
            Recipes(bad)
