"""The training split (scenes whole, nested seeded budgets) and the self-training merge rule."""

from __future__ import annotations

import pytest

from cm3d_pipeline.boxes import boxes_table, empty_boxes
from cm3d_pipeline.training.errors import TrainingDataError
from cm3d_pipeline.training.self_training import merge_self_training_labels
from cm3d_pipeline.training.split import SplitConfig, TrainingSplit, budget_name, budget_pct, make_split

SCENES = {f"s{i}": 10 for i in range(10)}


def test_scenes_go_whole_to_train_or_val_and_budgets_are_nested() -> None:
    split = make_split(SCENES, SplitConfig(val_fraction=0.2, seed=3))
    assert len(split.val_scenes) == 2 and not set(split.val_scenes) & set(split.train_scenes)
    assert {r.scene for r in split.val_frames} == set(split.val_scenes) and len(split.train_frames) == 80
    sizes = {k: len(v) for k, v in split.labelled.items()}
    assert sizes == {"5pct": 4, "10pct": 8, "20pct": 16, "100pct": 80}
    assert set(split.labelled["5pct"]) <= set(split.labelled["10pct"]) <= set(split.labelled["20pct"])
    assert split.role(split.labelled["5pct"][0], "5pct") == "labelled"
    assert split.role(split.val_frames[0], "5pct") == "val"
    assert len(split.unlabelled("5pct")) == 76
    assert TrainingSplit.from_dict(split.to_dict()) == split


def test_the_split_is_seeded_and_consecutive_sampling_takes_a_block() -> None:
    a, b = make_split(SCENES, SplitConfig(seed=1)), make_split(SCENES, SplitConfig(seed=1))
    assert a == b and make_split(SCENES, SplitConfig(seed=2)) != a
    block = make_split(SCENES, SplitConfig(seed=1, sampling="consecutive")).labelled["10pct"]
    order = list(make_split(SCENES, SplitConfig(seed=1)).train_frames)
    positions = sorted(order.index(r) for r in block)
    gaps = [q - p for p, q in zip(positions, positions[1:])]
    assert sum(g != 1 for g in gaps) <= 1  # one block, possibly wrapping around


def test_explicit_scenes_and_bad_splits() -> None:
    split = make_split(SCENES, SplitConfig(val_scenes=("s9",), budgets_pct=(50.0,)))
    assert split.val_scenes == ("s9",) and len(split.labelled["50pct"]) == 45
    with pytest.raises(TrainingDataError, match="no validation scene"):
        make_split(SCENES, SplitConfig(val_fraction=0.0))
    with pytest.raises(TrainingDataError, match=r"budget 0.5pct labels 0 of the 80 train frames"):
        make_split(SCENES, SplitConfig(budgets_pct=(0.5,)))
    with pytest.raises(TrainingDataError, match=r"scenes \['nope'\] are not registered"):
        make_split(SCENES, SplitConfig(val_scenes=("nope",)))
    with pytest.raises(TrainingDataError, match="no training scene left"):
        make_split({"a": 3}, SplitConfig(val_fraction=0.5))
    assert budget_name(5) == "5pct" and budget_pct("2.5pct") == 2.5


def _boxes(rows: list[tuple[str, float, float, float]], source: str) -> object:
    return boxes_table({"class": [r[0] for r in rows], "x": [r[1] for r in rows], "y": [r[2] for r in rows],
                        "z": [0.0] * len(rows), "length": [4.0] * len(rows), "width": [2.0] * len(rows),
                        "height": [1.5] * len(rows), "yaw": [0.0] * len(rows), "score": [r[3] for r in rows],
                        "source": source})


def test_self_training_keeps_confident_detections_and_uncovered_pseudo_labels() -> None:
    preds = _boxes([("car", 0.0, 0.0, 0.9), ("car", 20.0, 0.0, 0.2), ("pedestrian", 5.0, 5.0, 0.5)], "centerpoint@abc")
    pseudo = _boxes([("car", 1.0, 0.5, 0.6),          # covered by the confident car (1.25 m^2 < 4)
                     ("car", 20.0, 0.0, 0.7),         # the detection there is below the threshold: kept
                     ("bicycle", 5.0, 5.0, 0.4),      # another class at the pedestrian: kept
                     ("pedestrian", 5.5, 5.0, 0.4)],  # 0.25 m^2 > 0.175: not covered, kept
                    "cm3d")
    out = merge_self_training_labels(preds, pseudo, score_threshold=0.3)
    got = sorted(zip(out.column("class").to_pylist(), out.column("x").to_pylist(), out.column("source").to_pylist()))
    assert got == [("bicycle", 5.0, "cm3d"), ("car", 0.0, "centerpoint@abc"), ("car", 20.0, "cm3d"),
                   ("pedestrian", 5.0, "centerpoint@abc"), ("pedestrian", 5.5, "cm3d")]
    assert merge_self_training_labels(preds, empty_boxes(), score_threshold=0.95).num_rows == 0
    assert merge_self_training_labels(empty_boxes(), pseudo).num_rows == 4
