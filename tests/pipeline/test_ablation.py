"""`cm3d ablation` regenerates the refinement table by configuration alone."""

from __future__ import annotations

import json
from pathlib import Path

from cm3d_pipeline.commands.ablation import flat_overrides, run_ablation
from cm3d_pipeline.labeling.config import LabelingConfig, ablation_configs
from cm3d_pipeline.labelstore import LabelStore
from cm3d_pipeline.synth import SynthConfig, generate_scene
from resources.models import Detector2D, Segmenter
import pytest

pytestmark = pytest.mark.slow  # whole DAG runs or subprocesses (pyproject: markers)


def test_rows_are_cumulative_and_round_trip_as_overrides() -> None:
    rows = ablation_configs()
    assert list(rows) == ["baseline", "+prompts", "+accumulation", "+erosion", "+compensation", "+nms", "+late_fusion",
                          "+ground", "+motion", "+heading_fit", "+centre_fit", "+box_depth", "+lidar_proposals", "+tracks",
                          "+static_boxes", "+traffic_facing", "+persistence", "+track_score"]
    assert not rows["baseline"].nms.enabled and rows["+late_fusion"].fusion.enabled and rows["+late_fusion"].lift.compensate_medoid
    for config in rows.values():
        assert LabelingConfig().with_overrides(**json.loads(json.dumps(flat_overrides(config)))) == config


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One synthetic scene (2 keyframes, 640x360 cameras), shared read-only by the module's tests."""
    logs = tmp_path_factory.mktemp("ablation") / "logs"
    generate_scene(logs / "synth-0000.mcap", SynthConfig().with_overrides(num_keyframes=2, image_width=640, image_height=360),
                   seed=0, name="synth-0000")
    return logs


def test_ablation_writes_a_table_with_one_row_per_configuration(logs: Path, tmp_path: Path) -> None:
    all_rows = ablation_configs()
    rows = {name: all_rows[name] for name in ("+erosion", "+compensation")}
    table = run_ablation(tmp_path / "ablation", logs, detector=Detector2D(backend="oracle"), segmenter=Segmenter(backend="box"), rows=rows)
    assert [r["row"] for r in table] == ["+erosion", "+compensation"]
    assert all(0.0 < r["mAP"] <= 1.0 for r in table)
    # Compensation moves lifted centres toward the truth: translation error must fall.
    assert table[1]["mATE"] < table[0]["mATE"]
    assert table[1]["delta_mAP"] == table[1]["mAP"] - table[0]["mAP"]
    text = (tmp_path / "ablation" / "ablation.md").read_text()
    assert "| +compensation |" in text and "21.8" in text
    assert json.loads((tmp_path / "ablation" / "ablation.json").read_text()) == table
    # Each row has its own label store, with masks stored without the 2D stage's erosion.
    assert LabelStore(tmp_path / "ablation" / "labels" / "erosion").frames("fused_pseudo_labels", "synth-0000") == ["000", "001"]


def test_ablation_asset_reads_the_rows_cm3d_ablation_ran(logs: Path, tmp_path: Path) -> None:
    import dagster as dg

    from assets.evaluation import ablation_table
    from cm3d_pipeline.orchestration import definitions as d

    resources = d.build_resources(log_dir=str(logs), label_root=str(tmp_path / "labels"))
    config = {"ops": {"ablation_table": {"config": {"out_dir": str(tmp_path / "ablation"), "rows": ["+nms"]}}}}
    with dg.instance_for_test() as instance:
        # before the rows ran: one clear error naming the row and the command
        failed = dg.materialize([ablation_table], resources=resources, run_config=config, instance=instance, raise_on_error=False)
        assert not failed.success
        error = failed.get_step_failure_events()[0].step_failure_data.error
        assert "'+nms' has no results" in error.message and "cm3d ablation" in error.message
        run_ablation(tmp_path / "ablation", logs, detector=Detector2D(backend="oracle"), segmenter=Segmenter(backend="box"),
                     rows={"+nms": ablation_configs()["+nms"]})
        result = dg.materialize([ablation_table], resources=resources, run_config=config, instance=instance)
    (row,) = LabelStore(tmp_path / "labels").read("ablation_table")
    assert result.output_for_node("ablation_table") == [row]
    assert row["row"] == "+nms" and 0.0 < row["mAP"] <= 1.0
    assert "| +nms |" in (tmp_path / "ablation" / "ablation.md").read_text()
