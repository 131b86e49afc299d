"""`cm3d demo` runs offline end to end through Dagster and can be run again in the same folder."""

from __future__ import annotations

from pathlib import Path

import dagster as dg

from cm3d_pipeline.cli import main
from cm3d_pipeline.labelstore import LabelStore


def test_demo_end_to_end_twice(tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.delenv("DAGSTER_HOME", raising=False)  # without it, the demo keeps its instance in <out>/dagster
    out = tmp_path / "demo"
    for _ in range(2):
        assert main(["demo", "--out", str(out), "--scenes", "2", "--keyframes", "2"]) == 0
    printed = capsys.readouterr().out
    assert "scene synth-0001: 2 keyframes" in printed and "dagster dev -w workspace.yaml" in printed
    store = LabelStore(out / "labels")
    assert store.scenes("ground_truth_boxes") == ["synth-0000", "synth-0001"]
    assert store.frames("ground_truth_boxes", "synth-0000") == ["000", "001"]
    gt = store.read("scene_ground_truth", "synth-0000")
    assert gt.num_rows > 20 and set(gt.column("frame").to_pylist()) == {0, 1}
    # The persistent instance in <out>/dagster holds the runs of both invocations.
    instance = dg.DagsterInstance.from_config(str(out / "dagster"))
    assert len(instance.get_runs()) == 2 * (2 * 3 + 1)
    assert sorted(instance.get_dynamic_partitions("scene")) == ["synth-0000", "synth-0001"]
