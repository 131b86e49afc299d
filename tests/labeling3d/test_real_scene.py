"""A whole real scene (nuScenes scene-0523 as an extract comes, ../shared/data): labels that use the scene.

The pinned small version of docs/3d-stages.md's real-scene table: the extract imported as it
comes, 2D boxes projected from the ground truth (the oracle, exact) with the box segmenter (the
GrabCut rows of the table take minutes), the 3D stages of the DAG in-process, scored by the
project's evaluator. The paper's refinements against the defaults (box depth, tracks, one box
per static object, traffic facing, persistence): better centres, headings and NDS, no worse mAP.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from bench.study_label_quality import cached_masks, score
from cm3d_pipeline.importers.nuscenes import import_nuscenes
from cm3d_pipeline.labeling.config import LabelingConfig, ablation_configs
from cm3d_pipeline.sensors.reader import SceneLog

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def scene_log(nusc_scene_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    (result,) = import_nuscenes(nusc_scene_dir, tmp_path_factory.mktemp("scene0523"), version="v1.0-mini-extract")
    assert (result.keyframes, result.sweeps, result.images) == (40, 40, 240)
    with SceneLog(result.path) as log:
        assert log.info.keyframes_only  # no sweep files: its sweeps are its keyframes, nothing to accumulate
    return result.path


def test_scene_level_labels_beat_the_papers_on_a_real_scene(scene_log: Path, tmp_path: Path) -> None:
    masks = cached_masks([scene_log], tmp_path, "oracle", 80, 0.0, 0.0, "box", oracle_min_lidar_points=1)
    paper = score([scene_log], masks, ablation_configs()["+late_fusion"])
    ours = score([scene_log], masks, LabelingConfig())
    print(f"scene-0523, oracle 2D + box masks: paper {paper}\n  defaults {ours}")
    # Measured 2026-12-25 (keyframes alone, sweeps.max_lag_s; nearest-first tracks; the static-centre rule): paper mAP
    # 0.192, NDS 0.142, mATE 0.928, mAOE 1.661, mAVE 1.694; defaults 0.315, 0.282, 0.639, 1.179, 0.520. (2026-12-18, the two past keyframes accumulated:
    # paper 0.174, 0.127, 0.984, 1.449; defaults 0.185, 0.168, 0.676, 1.121, mAVE 3.8.)
    assert ours["mAP"] >= paper["mAP"] + 0.08 and ours["mAP"] >= 0.29
    assert ours["mATE"] <= paper["mATE"] - 0.2
    assert ours["mAOE"] <= paper["mAOE"] - 0.4
    assert ours["NDS"] >= paper["NDS"] + 0.08
    assert ours["mAVE"] <= paper["mAVE"] - 0.7  # velocities from the tracks
