"""`cm3d demo` runs offline end to end through Dagster and can be run again in the same folder."""

from __future__ import annotations

from pathlib import Path

import dagster as dg

from cm3d_pipeline.commands.cli import main
from cm3d_pipeline.labelstore import LabelStore
import pytest

pytestmark = pytest.mark.slow  # whole DAG runs or subprocesses (pyproject: markers)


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
    # The local runs left nothing for the daemon: a tick of each discovery sensor and of the relabel
    # schedule of the demo's code location (CM3D_HOME=<out>, as the printed `dagster dev` line) requests nothing.
    from cm3d_pipeline.orchestration import definitions as d

    monkeypatch.setenv("CM3D_HOME", str(out))
    defs = d.code_location()
    resources = {"sensor_logs": d.build_resources(log_dir=str(out / "logs"))["sensor_logs"]}  # what the sensors read
    for name in ("scene_log_sensor", "scene_frames_sensor"):
        result = defs.get_sensor_def(name)(dg.build_sensor_context(instance=instance, resources=resources))
        assert not result.run_requests, (name, [r.partition_key or r.tags for r in result.run_requests])
        assert not [r for r in result.dynamic_partitions_requests or [] if getattr(r, "partition_keys", None)], name
    tick = defs.get_schedule_def("relabel_schedule").evaluate_tick(dg.build_schedule_context(instance=instance))
    assert not tick.run_requests, tick.skip_message
