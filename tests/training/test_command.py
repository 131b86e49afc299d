"""`cm3d train` -> `cm3d predict` -> `cm3d eval` end to end, and the commands' bad-input errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from cm3d_pipeline.commands import cli
from cm3d_pipeline.sensors.reader import SceneLog

pytestmark = pytest.mark.slow  # whole DAG runs or subprocesses (pyproject: markers)

REPO = Path(__file__).resolve().parents[2]
SMALL_RANGE = "grid.point_range_m=[-25.6,-25.6,-5,25.6,25.6,3]"


@pytest.fixture(scope="module")
def trained(train_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny detector trained on the fixture's 6 ground-truth frames (25 m range, 24 epochs x 6 steps at lr 5e-3, ~20 s:
    40 epochs at the preset's 1e-3 learned no better, 0.439 mAP)."""
    run = tmp_path_factory.mktemp("run")
    code = cli.main(["train", "--logs", str(train_root / "logs"), "--labels", str(train_root / "labels"), "--targets",
                     "ground_truth_boxes", "--preset", "tiny", "--epochs", "24", "--lr", "5e-3", "--batch-size", "1",
                     "--set", SMALL_RANGE, "--out", str(run)])
    assert code == 0
    return run


def test_train_writes_checkpoint_and_summary(trained: Path) -> None:
    summary = json.loads((trained / "train.json").read_text())
    assert (trained / "checkpoint.pt").is_file() and summary["finished"]
    assert summary["preset"] == "tiny" and summary["num_frames"] == 6 and len(summary["epochs"]) == 24
    assert summary["config"]["augment"]["copy_paste"] is True  # auto: every target box is ground truth
    assert summary["targets"]["asset"] == "ground_truth_boxes" and summary["targets"]["boxes_used"] > 50
    assert summary["epochs"][-1]["loss"] < 0.2 * summary["epochs"][0]["loss"]
    assert summary["seconds"] > 0 and summary["epochs"][0]["frames_per_s"] > 0


def test_predictions_cover_every_keyframe_and_evaluate(train_root: Path, trained: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    pred, gt, metrics = tmp_path / "pred.json", tmp_path / "gt.json", tmp_path / "metrics.json"
    assert cli.main(["predict", "--checkpoint", str(trained / "checkpoint.pt"), "--logs", str(train_root / "logs"),
                     "--out", str(pred), "--gt-out", str(gt)]) == 0
    doc = json.loads(pred.read_text())
    tokens = []
    for scene in ("synth-0000", "synth-0001"):
        with SceneLog(train_root / "logs" / f"{scene}.mcap") as log:
            tokens += [kf.token for kf in log.info.keyframes]
    assert list(doc["results"]) == tokens  # the sample tokens `cm3d export` writes
    boxes = [b for v in doc["results"].values() for b in v]
    assert boxes and all(len(b["size"]) == 3 and len(b["rotation"]) == 4 for b in boxes)
    assert max(len(v) for v in doc["results"].values()) <= 83
    assert cli.main(["eval", "--gt", str(gt), "--pred", str(pred), "--max-range", "25", "--out", str(metrics)]) == 0
    result = json.loads(metrics.read_text())
    # history: 0.4745 when written (tiny preset, seed 0, 6 frames x 40 epochs at 1e-3, torch 2.13 CPU); 0.466 at 24 epochs
    # at 5e-3 (0.339 at 20)
    assert result["mAP"] >= 0.35
    assert result["per_class_AP"]["truck"]["2.0"] > 0.8
    # one scene at a time gives the same sample tokens as that scene's export
    one = tmp_path / "one.json"
    assert cli.main(["predict", "--checkpoint", str(trained / "checkpoint.pt"), "--logs", str(train_root / "logs"),
                     "--scenes", "synth-0001", "--out", str(one)]) == 0
    assert list(json.loads(one.read_text())["results"]) == tokens[3:]


def _cm3d(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cm3d_pipeline.commands.cli", *args], capture_output=True, text=True,
                          env=dict(os.environ, PYTHONPATH=str(REPO)))


def test_bad_input_fails_with_one_line_naming_the_problem(train_root: Path, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    base = ["train", "--logs", str(train_root / "logs"), "--labels", str(train_root / "labels"), "--preset", "tiny",
            "--out", str(tmp_path / "run")]
    r = _cm3d(*base, "--targets", "fused_pseudo_labels")  # as a user sees it: exit status and stderr of the command
    assert r.returncode == 2 and "target asset 'fused_pseudo_labels': nothing stored" in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    # the rest in this process (the same main; an interpreter start each saved)
    for argv, message in ((base + ["--targets", "ground_truth_boxes", "--set", "optim.epochs=0"], "optim.epochs=0: must be >= 1"),
                          (base + ["--targets", "ground_truth_boxes", "--init", str(tmp_path / "missing.pt")], "missing.pt: no such file"),
                          (["predict", "--checkpoint", str(train_root / "logs" / "synth-0000.mcap"), "--logs", str(train_root / "logs"),
                            "--out", str(tmp_path / "p.json")], "synth-0000.mcap: cannot be read")):
        assert cli.main(argv) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "run").exists() and not (tmp_path / "p.json").exists()
