"""The documented command lines: `cm3d label` (quiet, with metrics, one label root per instance) and
`dagster asset materialize`."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from cm3d_pipeline.labelstore import LabelStore
from cm3d_pipeline.synth import SynthConfig, generate_scene

pytestmark = pytest.mark.slow  # whole DAG runs or subprocesses (pyproject: markers)

REPO = Path(__file__).resolve().parents[2]
FRAME_SELECTION = "tag:cm3d/frame_stage"  # docs/pipeline.md


@pytest.fixture()
def logs(tmp_path: Path) -> Path:
    generate_scene(tmp_path / "logs" / "synth-0000.mcap",
                   SynthConfig().with_overrides(num_keyframes=2, image_width=320, image_height=180), seed=0, name="synth-0000")
    return tmp_path / "logs"


def _env(tmp_path: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("CM3D_VERBOSE",)}
    env.update(DAGSTER_HOME=str(tmp_path / "dagster"), CM3D_HOME=str(tmp_path), PYTHONPATH=str(REPO))
    return env


def _run(cmd: list[str], tmp_path: Path) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=REPO, env=_env(tmp_path), capture_output=True, text=True, timeout=600)


def test_dagster_asset_materialize_runs_the_manifest_and_every_per_frame_stage_of_a_scene(logs: Path, tmp_path: Path) -> None:
    in_process = tmp_path / "in_process.yaml"  # docs/pipeline.md: one process per run instead of one per step
    in_process.write_text("execution:\n  config:\n    in_process: {}\n")
    dagster = [sys.executable, "-m", "dagster", "asset", "materialize", "-m", "cm3d_pipeline.definitions", "-c", str(in_process)]
    registered = _run([sys.executable, "-m", "cm3d_pipeline.commands.cli", "register", "--logs", str(logs)], tmp_path)
    assert registered.returncode == 0, registered.stderr[-2000:]
    manifest = _run(dagster + ["--select", "scene_manifest", "--partition", "synth-0000"], tmp_path)
    assert manifest.returncode == 0, manifest.stderr[-3000:]
    frames = _run(dagster + ["--select", FRAME_SELECTION, "--partition-range", "000|synth-0000...001|synth-0000"], tmp_path)
    assert frames.returncode == 0, frames.stderr[-3000:]
    # the code location is quiet (Dagster's CLI itself still warns that `dagster asset materialize` is superseded)
    warnings = [line for line in (frames.stdout + frames.stderr).splitlines() if "BetaWarning" in line or "PreviewWarning" in line]
    assert warnings == [], warnings[:5]
    store = LabelStore(tmp_path / "labels")
    assert store.frames("fused_pseudo_labels", "synth-0000") == ["000", "001"]
    assert store.frames("camera_masks", "synth-0000") == ["000", "001"]


def test_cm3d_materialize_runs_a_mixed_selection_per_scene(logs: Path, tmp_path: Path, monkeypatch, capsys) -> None:
    """The selection Dagster's CLI refuses ("*fused_pseudo_labels" spans scene and scene x frame) runs in order."""
    from cm3d_pipeline.commands import cli

    for key, value in _env(tmp_path).items():
        monkeypatch.setenv(key, value)
    assert cli.main(["materialize", "--select", "*fused_pseudo_label"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "fused_pseudo_label" in err and "tag:cm3d/frame_stage" in err
    assert cli.main(["materialize", "--select", "*fused_pseudo_labels"]) == 0
    out = capsys.readouterr().out
    assert "synth-0000: materialized scene_manifest" in out and "fused_pseudo_labels over 2 keyframes" in out
    assert "not run here (not per scene): fusion_calibration" in out
    assert LabelStore(tmp_path / "labels").frames("fused_pseudo_labels", "synth-0000") == ["000", "001"]


def test_cm3d_label_records_its_label_root_for_the_code_location(logs: Path, tmp_path: Path, monkeypatch, capsys) -> None:
    """One instance, one label root: after `cm3d label --labels Y`, `dagster asset materialize` on the same
    instance reads Y with no CM3D_* variable set, and a second root on that instance is refused in one line."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("CM3D_")}
    env.update(HOME=str(tmp_path / "home"), DAGSTER_HOME=str(tmp_path / "dagster"), PYTHONPATH=str(REPO))

    def run(*cmd: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", *cmd], cwd=REPO, env=env, capture_output=True, text=True, timeout=600)

    labels = tmp_path / "my-labels"
    done = run("cm3d_pipeline.commands.cli", "label", "--logs", str(logs), "--labels", str(labels), "--detector", "oracle",
               "--segmenter", "box", "--scenes", "synth-0000")
    assert done.returncode == 0, done.stderr[-2000:]
    assert f"now reads labels from {labels}" in done.stdout
    # quiet, with metrics: no library warnings or migration chatter, a few lines in all
    text = done.stdout + done.stderr
    assert "scene synth-0000: 2 keyframes," in done.stdout and "mAP " in done.stdout and "NDS " in done.stdout
    noise = [line for line in text.splitlines() if "Warning" in line or "Context impl" in line or "stamp_revision" in line]
    assert noise == [], noise
    assert len(text.splitlines()) < 15
    assert "enabled: false" in (tmp_path / "dagster" / "dagster.yaml").read_text()  # telemetry off in a new home
    in_process = tmp_path / "in_process.yaml"
    in_process.write_text("execution:\n  config:\n    in_process: {}\n")
    again = run("dagster", "asset", "materialize", "-m", "cm3d_pipeline.definitions", "-c", str(in_process),
                "--select", "camera_masks", "--partition", "001|synth-0000")
    assert again.returncode == 0, again.stderr[-3000:]
    assert LabelStore(labels).find("camera_masks", "synth-0000", "001") is not None
    assert not (tmp_path / "home" / ".cm3d" / "labels").exists()
    # bad input in this process, with the same environment (no interpreter start for a one-line refusal)
    from cm3d_pipeline.commands import cli

    for key in [k for k in os.environ if k.startswith("CM3D_")]:
        monkeypatch.delenv(key)
    for key in ("HOME", "DAGSTER_HOME"):
        monkeypatch.setenv(key, env[key])
    capsys.readouterr()
    assert cli.main(["label", "--logs", str(logs), "--scenes", "nope"]) == 2
    err = capsys.readouterr().err
    assert "scenes ['nope'] have no log" in err and len(err.strip().splitlines()) == 1
    assert cli.main(["label", "--logs", str(logs), "--labels", str(tmp_path / "other"), "--detector", "oracle"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err[-2000:]
    assert str(labels) in err and str(tmp_path / "other") in err and "DAGSTER_HOME" in err
