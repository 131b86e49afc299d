"""Asset checks pass on fresh labels and fail on corrupted ones, naming the frame and the box."""

from __future__ import annotations

from pathlib import Path

import dagster as dg
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from assets.checks import ASSET_CHECKS, FRAME_CHECKS
from cm3d_pipeline.orchestration import definitions as d
from cm3d_pipeline.labelstore import LabelStore
from cm3d_pipeline.orchestration.local_runs import run_scenes
from cm3d_pipeline.synth import SynthConfig, generate_scene
from resources.labeling import LabelingSettings
from resources.models import Detector2D, Segmenter

MODELS = {"detector": Detector2D(backend="oracle"), "segmenter": Segmenter(backend="box")}


def _results(result: dg.ExecuteInProcessResult) -> dict[str, dg.AssetCheckEvaluation]:
    return {e.check_name: e for e in result.get_asset_check_evaluations()}


def _stored(instance: dg.DagsterInstance) -> dict[str, list]:
    """Every execution of every asset check the instance recorded, newest first, by check name."""
    keys = d.code_location().resolve_asset_graph().asset_check_keys
    return {k.name: instance.event_log_storage.get_asset_check_execution_history(k, limit=100) for k in keys}


def test_every_per_frame_labeling_asset_has_a_check() -> None:
    checked = {key.asset_key.path[-1] for c in FRAME_CHECKS for key in c.check_keys}
    assert checked == {a.key.path[-1] for a in d.FRAME_ASSETS}
    blocking = {key.asset_key.path[-1] for c in FRAME_CHECKS for key in c.check_keys if c.get_spec_for_check_key(key).blocking}
    assert blocking == {"fused_pseudo_labels", "ground_truth_boxes"}
    assert set(d.code_location().resolve_asset_graph().asset_check_keys) >= {k for c in ASSET_CHECKS for k in c.check_keys}


def test_checks_pass_on_fresh_labels_and_fail_on_corrupted_ones(tmp_path: Path) -> None:
    logs, labels = tmp_path / "logs", tmp_path / "labels"
    generate_scene(logs / "synth-0000.mcap", SynthConfig().with_overrides(num_keyframes=2, image_width=320, image_height=180),
                   seed=0, name="synth-0000")
    with dg.instance_for_test() as instance:
        run_scenes(instance, logs, labels, resources=MODELS, log_level="WARNING")
        # the scene run resolved every check it ran (the UI shows a result, not PLANNED), once per run
        stored = _stored(instance)
        assert {name for name, runs in stored.items() if runs} == {k.name for c in ASSET_CHECKS for k in c.check_keys}
        assert all(len(runs) == 1 and runs[0].status.value == "SUCCEEDED" for runs in stored.values() if runs), \
            {name: [(r.status.value, r.partition) for r in runs] for name, runs in stored.items()}
        resources = d.build_resources(log_dir=str(logs), label_root=str(labels), **MODELS)

        def run_checks() -> dict[str, dg.AssetCheckEvaluation]:
            selection = dg.AssetSelection.checks(*FRAME_CHECKS)
            # the checks alone run unpartitioned (as the UI's "execute checks"): every stored frame
            result = dg.materialize([*d.ALL_ASSETS, *ASSET_CHECKS], selection=selection, instance=instance, resources=resources,
                                    raise_on_error=False)
            return _results(result)

        fresh = run_checks()
        assert len(fresh) == sum(len(list(c.check_keys)) for c in FRAME_CHECKS) == 12 and all(e.passed for e in fresh.values()), \
            {k: e.description for k, e in fresh.items() if not e.passed}
        # corrupt one frame: a NaN centre, a 30 m car, a box 300 m away; an NMS box that is not an input
        store = LabelStore(labels)
        fused = store.read("fused_pseudo_labels", "synth-0000", "001")
        assert fused.num_rows >= 3
        x = fused.column("x").to_numpy().copy()
        length = fused.column("length").to_numpy().copy()
        x[0], x[2] = np.nan, x[2] + 300.0
        length[1] = 30.0
        classes = fused.column("class").to_pylist()
        classes[1] = "car"
        bad = fused.set_column(fused.schema.get_field_index("x"), "x", pa.array(x))
        bad = bad.set_column(bad.schema.get_field_index("length"), "length", pa.array(length))
        bad = bad.set_column(bad.schema.get_field_index("class"), "class", pa.array(classes))
        store.write("fused_pseudo_labels", bad, "synth-0000", "001")
        nms = store.read("nms_cuboids", "synth-0000", "000")
        moved = nms.set_column(nms.schema.get_field_index("y"), "y", pc.add(nms.column("y"), 0.5))
        store.write("nms_cuboids", moved, "synth-0000", "000")
        after = run_checks()
        failed = {k for k, e in after.items() if not e.passed}
        assert failed == {"fused_pseudo_labels_valid", "fused_pseudo_labels_plausible", "nms_cuboids_valid"}
        corrupt, odd = after["fused_pseudo_labels_valid"].description, after["fused_pseudo_labels_plausible"].description
        assert "synth-0000 frame 1" in corrupt and "box 0" in corrupt and "box 1" not in corrupt
        assert "box 1 (car) length 30" in odd and "box 2" in odd and "box 0" not in odd
        assert after["fused_pseudo_labels_valid"].severity == dg.AssetCheckSeverity.ERROR
        assert after["fused_pseudo_labels_plausible"].severity == dg.AssetCheckSeverity.WARN
        assert "frame 0" in after["nms_cuboids_valid"].description
        # the instance holds the failed result, naming the failing frame and its box, for the UI
        latest = _stored(instance)["fused_pseudo_labels_valid"][0]
        assert latest.status.value == "FAILED"
        evaluation = latest.event.dagster_event.event_specific_data
        listed = evaluation.metadata["failed_frames"].value
        assert list(listed) == ["001|synth-0000"] and "box 0" in listed["001|synth-0000"], listed
        assert evaluation.metadata["scenes"].value == ["synth-0000"] and evaluation.metadata["frames_checked"].value == 2
        # the size rule reads the configured prior table: a 22 m truck is within 3x of the llm
        # prior (8.0 m) but not of the dataset mean (6.89 m)
        frame0 = store.read("fused_pseudo_labels", "synth-0000", "000")
        lengths, kinds = frame0.column("length").to_numpy().copy(), frame0.column("class").to_pylist()
        lengths[0], kinds[0] = 22.0, "truck"
        frame0 = frame0.set_column(frame0.schema.get_field_index("length"), "length", pa.array(lengths))
        store.write("fused_pseudo_labels", frame0.set_column(frame0.schema.get_field_index("class"), "class", pa.array(kinds)),
                    "synth-0000", "000")
        assert "frame 0" not in run_checks()["fused_pseudo_labels_plausible"].description
        resources["labeling"] = LabelingSettings.from_overrides({"lift.shape_priors": "dataset_mean"})
        odd = run_checks()["fused_pseudo_labels_plausible"].description
        assert "synth-0000 frame 0: 1 problem: box 0 (truck) length 22" in odd, odd
