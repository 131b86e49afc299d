"""`cm3d demo` runs offline end to end through Dagster, can be run again in the same folder, and
leaves its code location nothing to do until a stage changes.

One demo folder for the module (2 scenes x 2 keyframes, `cm3d demo` run twice in it); the tests
only read it.
"""

from __future__ import annotations

import contextlib
import io

import dagster as dg
import pytest

from cm3d_pipeline.commands.cli import main
from cm3d_pipeline.labelstore import LabelStore

pytestmark = pytest.mark.slow  # whole DAG runs or subprocesses (pyproject: markers)

SCENES = ("synth-0000", "synth-0001")


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The demo folder and what both runs printed (without $DAGSTER_HOME: the instance is <out>/dagster)."""
    out = tmp_path_factory.mktemp("demo") / "demo"
    printed = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(printed):
        mp.delenv("DAGSTER_HOME", raising=False)
        for _ in range(2):
            assert main(["demo", "--out", str(out), "--scenes", "2", "--keyframes", "2"]) == 0
    return {"out": out, "printed": printed.getvalue()}


@pytest.fixture()
def code_location(demo: dict, monkeypatch: pytest.MonkeyPatch):
    """The demo's code location, as the printed `dagster dev` line starts it (CM3D_HOME=<out>)."""
    from cm3d_pipeline.orchestration import definitions as d

    monkeypatch.setenv("CM3D_HOME", str(demo["out"]))
    monkeypatch.setenv("DAGSTER_HOME", str(demo["out"] / "dagster"))
    return d


def test_demo_end_to_end_twice(demo: dict, code_location) -> None:
    out, printed = demo["out"], demo["printed"]
    assert "scene synth-0001: 2 keyframes" in printed and "dagster dev -w workspace.yaml" in printed
    store = LabelStore(out / "labels")
    assert store.scenes("ground_truth_boxes") == list(SCENES)
    assert store.frames("ground_truth_boxes", "synth-0000") == ["000", "001"]
    gt = store.read("scene_ground_truth", "synth-0000")
    assert gt.num_rows > 20 and set(gt.column("frame").to_pylist()) == {0, 1}
    # The persistent instance in <out>/dagster holds the runs of both invocations.
    instance = dg.DagsterInstance.from_config(str(out / "dagster"))
    assert len(instance.get_runs()) == 2 * (2 * 3 + 1)
    assert sorted(instance.get_dynamic_partitions("scene")) == list(SCENES)
    # The local runs left nothing for the daemon: a tick of each discovery sensor and of the relabel
    # schedule of the demo's code location requests nothing.
    d = code_location
    defs = d.code_location()
    resources = {"sensor_logs": d.build_resources(log_dir=str(out / "logs"))["sensor_logs"]}  # what the sensors read
    for name in ("scene_log_sensor", "scene_frames_sensor"):
        result = defs.get_sensor_def(name)(dg.build_sensor_context(instance=instance, resources=resources))
        assert not result.run_requests, (name, [r.partition_key or r.tags for r in result.run_requests])
        assert not [r for r in result.dynamic_partitions_requests or [] if getattr(r, "partition_keys", None)], name
    tick = defs.get_schedule_def("relabel_schedule").evaluate_tick(dg.build_schedule_context(instance=instance))
    assert not tick.run_requests, tick.skip_message


def test_after_cm3d_demo_a_changed_stage_makes_every_scene_stale_below_it(demo: dict, code_location) -> None:
    """cm3d demo leaves resources.json, so the code location over the demo judges with the demo's models:
    nothing is stale (above), and a new code version of nms_cuboids marks it and what reads it, per scene."""
    from assets.lifting import nms_cuboids
    from assets.schedules import build_relabel_schedule

    d = code_location
    bumped = nms_cuboids.map_asset_specs(lambda spec: spec.replace_attributes(code_version="bumped"))
    assets = [bumped if a.key == nms_cuboids.key else a for a in d.FRAME_ASSETS]
    schedule = build_relabel_schedule(d.frames_job, assets, d.build_resources(**d.load_resource_settings()))
    instance = dg.DagsterInstance.from_config(str(demo["out"] / "dagster"))
    requests = schedule.evaluate_tick(dg.build_schedule_context(instance=instance)).run_requests or []
    stale = {r.tags["cm3d/relabel"]: sorted(k.path[-1] for k in r.asset_selection) for r in requests}
    assert stale == {s: ["fused_pseudo_labels", "nms_cuboids"] for s in SCENES}
