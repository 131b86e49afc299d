"""`cm3d eval` on the real nuScenes keyframe imported through the sensor-log format."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute  # noqa: F401

from cm3d_pipeline.commands.cli import main
from cm3d_pipeline.evaluation.config import NUSCENES_CLASS_RANGE_M
from cm3d_pipeline.evaluation.results_json import SampleRecord, boxes_to_ground_truth, boxes_to_results, write_json_atomic
from cm3d_pipeline.importers.nusc_sample import import_nusc_sample
from cm3d_pipeline.sensors import SceneLog


def test_ground_truth_against_itself_scores_one_on_present_classes(nusc_sample_dir: Path, tmp_path: Path, capsys) -> None:
    (result,) = import_nusc_sample(nusc_sample_dir, tmp_path / "logs", scene_name="scene-0061")
    with SceneLog(result.path) as log:
        kf = log.keyframe(0)
        gt = kf.annotations
        ego = tuple(float(v) for v in kf.sweep.T_global_from_ego[:3, 3])
        samples = [SampleRecord(token=kf.ref.token, scene="scene-0061", frame=0, timestamp_ns=kf.timestamp_ns, ego_translation=ego)]
    write_json_atomic(tmp_path / "gt.json", boxes_to_ground_truth(gt, samples))
    # Two GT boxes have NaN velocity (the devkit allows that in GT, not in predictions).
    # Predictions of GT boxes without LiDAR points would be false positives (the GT filter drops those).
    pred = gt.filter(pa.compute.greater(gt.column("num_points"), 0))
    for name in ("vx", "vy"):
        pred = pred.set_column(pred.schema.get_field_index(name), name, pa.array(np.nan_to_num(pred.column(name).to_numpy())))
    write_json_atomic(tmp_path / "pred.json", boxes_to_results(pred, samples))
    code = main(["eval", "--gt", str(tmp_path / "gt.json"), "--pred", str(tmp_path / "pred.json"), "--out", str(tmp_path / "m.json")])
    assert code == 0
    metrics = json.loads((tmp_path / "m.json").read_text())
    # Classes that survive the range and zero-point filters score AP 1 at every threshold.
    rows = gt.to_pylist()
    evaluated = {r["class"] for r in rows
                 if r["num_points"] > 0 and np.hypot(r["x"] - ego[0], r["y"] - ego[1]) < NUSCENES_CLASS_RANGE_M[r["class"]]}
    assert {"car", "pedestrian", "barrier", "traffic_cone", "truck"} <= evaluated
    for cls in evaluated:
        aps = metrics["per_class_AP"][cls]
        assert all(np.isclose(v, 1.0) for v in aps.values()), (cls, aps)
    assert "mAP" in capsys.readouterr().out
