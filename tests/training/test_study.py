"""`cm3d study label-efficiency`: the smoke preset in the default run, the ci preset on demand."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cm3d_pipeline import cli


def _rows(doc: dict) -> dict:
    return {(r["budget_pct"], r["init"], r["round"]): r for r in doc["rows"]}


def test_smoke_study_writes_the_table_through_dagster(tmp_path: Path) -> None:
    out = tmp_path / "study"
    assert cli.main(["study", "label-efficiency", "--out", str(out), "--preset", "smoke", "--budgets", "50,100"]) == 0
    doc = json.loads((out / "label_efficiency.json").read_text())
    assert doc["preset"] == "smoke" and doc["budgets_pct"] == [50.0, 100.0] and doc["rounds"] == 1 and doc["seconds"] > 0
    rows = _rows(doc)
    assert set(rows) == {(50.0, "scratch", 0), (50.0, "pseudo_pretrained", 0), (100.0, "scratch", 0),
                         (100.0, "pseudo_pretrained", 0), (50.0, "pseudo_pretrained", 1)}
    assert all(set(r) >= {"budget_pct", "init", "round", "mAP", "NDS"} for r in doc["rows"])
    assert doc["pseudo_labels"]["detector"] == "oracle" and doc["split"]["val"] == 3
    md = (out / "label_efficiency.md").read_text()
    assert "| 50 % |" in md and "label_efficiency.png" in md and (out / "label_efficiency.png").stat().st_size > 1000
    # the runs are in the study's own Dagster instance, as a user would find them
    assert (out / "dagster").is_dir() and (out / "labels" / "_models" / "pretrained_detector" / "checkpoints").is_dir()


@pytest.mark.study
@pytest.mark.parametrize("seed", [0, 1])
def test_ci_study_pretraining_beats_scratch_at_the_smallest_budget(tmp_path: Path, seed: int) -> None:
    out = tmp_path / "study"
    assert cli.main(["study", "label-efficiency", "--out", str(out), "--preset", "ci", "--seed", str(seed)]) == 0
    doc = json.loads((out / "label_efficiency.json").read_text())
    rows = _rows(doc)
    # history (torch 2.13 CPU, 2 cores): seed 0 +15.2 points (645 s), seed 1 +24.2 points (608 s)
    assert rows[(5.0, "pseudo_pretrained", 0)]["mAP"] - rows[(5.0, "scratch", 0)]["mAP"] >= 0.05
    assert doc["seconds"] < 900
