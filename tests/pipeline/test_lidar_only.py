"""LiDAR-only drives as a user meets them: the real Argoverse 2 snippet without its calibration
folder, beside a log whose camera image is corrupt, through `cm3d label`, `cm3d export` and
`cm3d eval` (the documented command lines, run as subprocesses)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from cm3d_pipeline.importers.av2 import import_av2
from cm3d_pipeline.labelstore import LabelStore
from cm3d_pipeline.synth import SynthConfig, generate_scene
from cm3d_pipeline.synth.faults import corrupt_jpeg

pytestmark = pytest.mark.slow  # whole DAG runs or subprocesses (pyproject: markers)

REPO = Path(__file__).resolve().parents[2]
LOG_ID = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
BROKEN = "aaa-broken"  # sorts first: its failure must not stop the scene after it
CLASS_AGNOSTIC_MAP = 0.1037  # the LiDAR-only labels of the two keyframes against their 60 evaluable GT boxes


def _cm3d(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "CM3D_VERBOSE"}
    env.update(DAGSTER_HOME=str(tmp_path / "dagster"), CM3D_HOME=str(tmp_path), PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-m", "cm3d_pipeline.commands.cli", *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=600)


@pytest.fixture(scope="module")
def labeled(av2_log_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, subprocess.CompletedProcess]:
    root = tmp_path_factory.mktemp("lidar_only")
    shutil.copytree(av2_log_dir / "val" / LOG_ID, root / "av2" / LOG_ID, ignore=shutil.ignore_patterns("calibration"))
    import_av2(root / "av2", root / "logs")
    whole = generate_scene(root / "src" / f"{BROKEN}.mcap", SynthConfig().with_overrides(num_keyframes=1, image_width=320,
                                                                                          image_height=180), seed=0, name=BROKEN)
    corrupt_jpeg(whole, root / "logs" / f"{BROKEN}.mcap")
    done = _cm3d(root, "label", "--logs", str(root / "logs"), "--labels", str(root / "labels"), "--detector", "oracle",
                 "--segmenter", "box")
    return root, done


def test_a_lidar_only_log_is_labeled_class_agnostic_and_a_broken_one_beside_it_is_reported(labeled: tuple) -> None:
    root, done = labeled
    assert done.returncode == 1, done.stderr[-3000:]  # one scene failed; the other is labeled
    failed = [line for line in done.stdout.splitlines() if line.startswith(f"scene {BROKEN}:")]
    assert len(failed) == 1 and "FAILED" in failed[0] and "/image" in failed[0] and "cannot be decoded" in failed[0], failed
    assert "1 of 2 scenes failed (aaa-broken); the others are labeled" in done.stderr
    ok = [line for line in done.stdout.splitlines() if line.startswith(f"scene {LOG_ID}:")]
    assert len(ok) == 1 and "26 pseudo-labels (object 26)" in ok[0] and "LiDAR-only, class-agnostic labels" in ok[0], ok
    store = LabelStore(root / "labels")
    fused, bev = dict(store.iter_frames("fused_pseudo_labels", LOG_ID)), dict(store.iter_frames("bev_boxes", LOG_ID))
    assert sorted(fused) == ["000", "001"]
    seen = Counter(t for table in fused.values() for t in table.column("track_id").to_pylist())
    for frame, table in fused.items():  # the LiDAR-only boxes themselves (scores calibrated: identity when not fitted)
        assert set(table.column("class").to_pylist()) == {"object"}
        np.testing.assert_allclose(table.column("x").to_numpy(), bev[frame].column("x").to_numpy())
        by_track = np.array([seen[t] / (seen[t] + 1) for t in table.column("track_id").to_pylist()])  # tracks.track_score
        np.testing.assert_allclose(table.column("score").to_numpy(), bev[frame].column("score").to_numpy() * by_track, atol=1e-6)
    metrics = store.read("pseudo_label_eval", LOG_ID)
    assert metrics["class_agnostic_boxes"] == 26 and metrics["class_agnostic"]["mAP"] == pytest.approx(CLASS_AGNOSTIC_MAP, abs=0.003)


def test_class_agnostic_export_and_eval_score_them_in_one_command_each(labeled: tuple) -> None:
    root, _ = labeled
    out = root / "exports"
    plain = _cm3d(root, "export", "--format", "nuscenes", "--labels", str(root / "labels"), "--scenes", LOG_ID, "--out", str(out))
    assert plain.returncode == 0, plain.stderr
    notes = [line for line in plain.stderr.splitlines() if "class-agnostic boxes" in line]
    assert len(notes) == 1 and "add --class-agnostic" in notes[0], plain.stderr
    assert all(r == [] for r in json.loads((out / f"{LOG_ID}_results.json").read_text())["results"].values())
    agnostic = _cm3d(root, "export", "--format", "nuscenes", "--class-agnostic", "--labels", str(root / "labels"),
                     "--scenes", LOG_ID, "--out", str(out))
    assert agnostic.returncode == 0 and agnostic.stderr == "", agnostic.stderr
    results = out / f"{LOG_ID}_results_class_agnostic.json"
    doc = json.loads(results.read_text())
    assert doc["meta"]["class_agnostic"] and not doc["meta"]["use_camera"]
    assert sum(len(r) for r in doc["results"].values()) == 26
    gt = out / f"{LOG_ID}_gt.json"
    scored = _cm3d(root, "eval", "--gt", str(gt), "--pred", str(results), "--protocol", "class-agnostic", "--out", str(root / "m.json"))
    assert scored.returncode == 0, scored.stderr
    assert json.loads((root / "m.json").read_text())["mAP"] == pytest.approx(CLASS_AGNOSTIC_MAP, abs=0.003)
    per_class = _cm3d(root, "eval", "--gt", str(gt), "--pred", str(results))
    assert per_class.returncode == 2 and "score them with --protocol class-agnostic" in per_class.stderr
    assert len(per_class.stderr.strip().splitlines()) == 1
