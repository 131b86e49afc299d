"""The offline defaults end to end on the real nuScenes keyframe: coco-ssd + GrabCut -> lifted boxes.

Measured 2026-12-12 (first version): CAM_FRONT at score >= 0.3 gives 13 detections, 12 boxes;
7 cars and 1 pedestrian land within 2.5 m / 1.5 m of a ground-truth box of their class.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pytest

from cm3d_pipeline.importers.nusc_sample import import_nusc_sample
from cm3d_pipeline.labeling.accumulate import accumulate_sweeps
from cm3d_pipeline.labeling.config import LiftConfig
from cm3d_pipeline.labeling.detectors import detect_keyframes
from cm3d_pipeline.labeling.detectors.coco_ssd import CocoSsdDetector
from cm3d_pipeline.labeling.lanes import LaneIndex
from cm3d_pipeline.labeling.lifting import FrameGeometry, lift_frame
from cm3d_pipeline.labeling.priors import load_shape_priors
from cm3d_pipeline.labeling.segmenters import segment_frame_detections
from cm3d_pipeline.labeling.segmenters.grabcut import GrabCutSegmenter
from cm3d_pipeline.sensors.reader import SceneLog


@pytest.fixture(scope="module")
def nusc_log(nusc_sample_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return Path(import_nusc_sample(nusc_sample_dir, tmp_path_factory.mktemp("nusc"))[0].path)


def _nearest_gt_distance(boxes, gt, cls: str) -> np.ndarray:
    mine = boxes.filter(pc.equal(boxes.column("class"), cls))
    theirs = gt.filter(pc.equal(gt.column("class"), cls))
    if mine.num_rows == 0 or theirs.num_rows == 0:
        return np.zeros(0)
    d = np.hypot(mine.column("x").to_numpy()[:, None] - theirs.column("x").to_numpy()[None],
                 mine.column("y").to_numpy()[:, None] - theirs.column("y").to_numpy()[None])
    return d.min(axis=1)


def test_offline_backends_put_boxes_on_cam_front_cars_and_pedestrians(nusc_log: Path) -> None:
    with SceneLog(nusc_log) as log:
        frame = log.keyframe(0)
        detections = detect_keyframes(log, [0], CocoSsdDetector(score_threshold=0.3), batch_size=6)[0]
        front = detections.filter(pc.equal(detections.column("camera"), "CAM_FRONT"))
        masks, _ = segment_frame_detections(log, 0, front, GrabCutSegmenter(), erosion_iterations=1, erosion_kernel_px=3)
        points = accumulate_sweeps(log.sweeps(0, 3), frame.T_ego_from_lidar)
        result = lift_frame(masks, points, FrameGeometry.from_keyframe(frame), LaneIndex.build(log.lanes),
                            load_shape_priors(), LiftConfig())
    boxes = result.boxes
    assert boxes.num_rows > 0 and np.all(np.isfinite(boxes.column("x").to_numpy()))
    cars = int(np.sum(_nearest_gt_distance(boxes, frame.annotations, "car") < 2.5))
    peds = int(np.sum(_nearest_gt_distance(boxes, frame.annotations, "pedestrian") < 1.5))
    print(f"offline CAM_FRONT: {front.num_rows} detections, {boxes.num_rows} boxes, {cars} cars / {peds} pedestrians on GT")
    assert cars >= 2 and peds >= 1
