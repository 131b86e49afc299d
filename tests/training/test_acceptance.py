"""The training core's acceptance run, on demand (`pytest -m study`, ~3 min on 2 cores):
`cm3d demo`, then `cm3d train --preset tiny` on its ground truth, `cm3d predict`, `cm3d eval`.
The default run covers the same path on a smaller set (test_command.py)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from cm3d_pipeline.commands import cli


@pytest.mark.study
def test_demo_train_predict_eval_fits_the_training_scenes(tmp_path: Path) -> None:
    started = time.perf_counter()
    d = tmp_path / "D"
    assert cli.main(["demo", "--out", str(d)]) == 0
    assert cli.main(["train", "--logs", str(d / "logs"), "--labels", str(d / "labels"), "--targets", "ground_truth_boxes",
                     "--preset", "tiny", "--out", str(d / "run")]) == 0
    for scene in ("synth-0000", "synth-0001"):
        pred = d / f"pred_{scene}.json"
        assert cli.main(["predict", "--checkpoint", str(d / "run" / "checkpoint.pt"), "--logs", str(d / "logs"),
                         "--scenes", scene, "--out", str(pred)]) == 0
        out = d / f"metrics_{scene}.json"
        assert cli.main(["eval", "--gt", str(d / "exports" / f"{scene}_gt.json"), "--pred", str(pred), "--out", str(out)]) == 0
        # history: 0.553 and 0.472 when written (torch 2.13 CPU, 2 cores)
        assert json.loads(out.read_text())["mAP"] >= 0.40
    assert time.perf_counter() - started < 600
