"""`cm3d export`, called through its own argparse parser on a hand-filled label store."""

from __future__ import annotations

import argparse
import io
import json
from pathlib import Path

import pytest

from cm3d_pipeline.errors import Cm3dError
from cm3d_pipeline.commands import export as command
from cm3d_pipeline.exports.foxglove import read_pseudo_labels
from cm3d_pipeline.labelstore import LabelStore
from cm3d_pipeline.scenes import build_manifest, frame_key
from cm3d_pipeline.sensors.reader import SceneLog
from tests.exports._helpers import log_ground_truth, noisy_boxes
from tests.tiny_logs import write_tiny_log


@pytest.fixture()
def store(tmp_path: Path) -> tuple[Path, Path]:
    """Logs tiny-a (3 keyframes) and tiny-b (2), and a label store with their manifests and boxes.

    tiny-b has no stored scene_ground_truth, so its GT file must come from the log.
    """
    logs, labels = tmp_path / "logs", tmp_path / "labels"
    s = LabelStore(labels)
    for scene, n in (("tiny-a", 3), ("tiny-b", 2)):
        path = write_tiny_log(logs / f"{scene}.mcap", scene=scene, num_keyframes=n, seed=n)
        with SceneLog(path) as log:
            s.write("scene_manifest", build_manifest(log), scene=scene)
        gt = log_ground_truth(path)
        boxes = noisy_boxes(gt)
        for i in range(n):
            s.write("fused_pseudo_labels", boxes.filter(boxes.column("frame").to_numpy() == i), scene=scene, frame=frame_key(i))
        if scene == "tiny-a":
            s.write("scene_ground_truth", gt, scene=scene)
    return logs, labels


def _run(*argv: str) -> tuple[int, list[str]]:
    parser = argparse.ArgumentParser(prog="cm3d export")
    command.add_arguments(parser)
    stream = io.StringIO()
    code = command.run(parser.parse_args(list(argv)), stream=stream)
    return code, stream.getvalue().splitlines()


def test_nuscenes_export_of_every_stored_scene(store: tuple[Path, Path], tmp_path: Path) -> None:
    logs, labels = store
    out = tmp_path / "out"
    code, printed = _run("--format", "nuscenes", "--labels", str(labels), "--logs", str(logs), "--out", str(out))
    assert code == 0
    assert printed == [str(out / f) for f in ("tiny-a_results.json", "tiny-a_gt.json", "tiny-b_results.json", "tiny-b_gt.json")]
    gt_b = json.loads((out / "tiny-b_gt.json").read_text())  # read from the log: one car per keyframe
    assert [len(v) for v in gt_b["results"].values()] == [1, 1]
    results_a = json.loads((out / "tiny-a_results.json").read_text())["results"]
    assert list(results_a) == LabelStore(labels).read("scene_manifest", "tiny-a")["keyframe_tokens"]


def test_foxglove_export_of_chosen_scenes(store: tuple[Path, Path], tmp_path: Path) -> None:
    logs, labels = store
    out = tmp_path / "out"
    code, printed = _run("--format", "foxglove", "--labels", str(labels), "--logs", str(logs), "--out", str(out),
                         "--scenes", "tiny-b")
    assert code == 0 and printed == [str(out / "tiny-b_pseudo_labels.mcap")]
    stored = LabelStore(labels)
    expected = [t for _, t in stored.iter_frames("fused_pseudo_labels", "tiny-b")]
    assert read_pseudo_labels(out / "tiny-b_pseudo_labels.mcap").column("x").to_pylist() == \
        [x for t in expected for x in t.column("x").to_pylist()]
    assert sorted(p.name for p in out.iterdir()) == ["tiny-b_pseudo_labels.mcap"]


def test_errors_name_what_is_missing(store: tuple[Path, Path], tmp_path: Path) -> None:
    logs, labels = store
    base = ("--labels", str(labels), "--out", str(tmp_path / "out"))
    with pytest.raises(Cm3dError, match="needs --logs"):
        _run("--format", "foxglove", *base)
    with pytest.raises(Cm3dError, match="no scene has stored boxes"):
        _run("--format", "nuscenes", *base, "--asset", "bev_boxes")
    with pytest.raises(Cm3dError, match="scene_manifest, scene nope"):
        _run("--format", "nuscenes", *base, "--scenes", "nope")
    (labels / "fused_pseudo_labels" / "tiny-a" / "001.parquet").unlink()
    with pytest.raises(Cm3dError, match=r"scene tiny-a: fused_pseudo_labels is not stored for frames \['001'\]"):
        _run("--format", "nuscenes", *base, "--scenes", "tiny-a")
    assert not (tmp_path / "out").exists()
