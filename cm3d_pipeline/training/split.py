"""The training split: train and val scenes, and each label budget's labelled train frames.

Scenes go whole to train or val (frames of one drive are correlated, so a frame split would
leak). A label budget K % labels round(K / 100 x train frames) frames, drawn by uniform frame
sampling (seeded, the paper's protocol) or as one consecutive block; budgets are nested (the 5 %
frames are among the 10 % frames), so rows differ only in how many labels they get.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal, Mapping, Sequence

import numpy as np

from cm3d_pipeline.errors import ConfigValueError
from cm3d_pipeline.training.errors import TrainingDataError
from cm3d_pipeline.training.frames import FrameRef

Sampling = Literal["uniform", "consecutive"]
DEFAULT_BUDGETS_PCT = (5.0, 10.0, 20.0, 100.0)


class SplitConfigError(ConfigValueError):
    config_name = "split config"


def budget_name(pct: float) -> str:
    """Partition key of a budget: 5 -> "5pct", 2.5 -> "2.5pct"."""
    return f"{pct:g}pct"


def budget_pct(name: str) -> float:
    """Inverse of budget_name."""
    if not name.endswith("pct"):
        raise SplitConfigError("budget", name, "a budget is written like '5pct'")
    try:
        return float(name[:-3])
    except ValueError as exc:
        raise SplitConfigError("budget", name, "a budget is written like '5pct'") from exc


@dataclass(frozen=True)
class SplitConfig:
    """How to split.

    Attributes:
        val_fraction: share of the scenes held out for validation (at least one scene).
        val_scenes: explicit validation scenes (overrides val_fraction).
        train_scenes: explicit training scenes (default: every scene not in val).
        seed: seeds the scene split and the frame sampling.
        budgets_pct: the label budgets, percent of the train frames.
        sampling: "uniform" frames or one "consecutive" block.
    """

    val_fraction: float = 0.2
    val_scenes: tuple[str, ...] = ()
    train_scenes: tuple[str, ...] = ()
    seed: int = 0
    budgets_pct: tuple[float, ...] = DEFAULT_BUDGETS_PCT
    sampling: Sampling = "uniform"

    def __post_init__(self) -> None:
        SplitConfigError.require(0 <= self.val_fraction < 1, "val_fraction", self.val_fraction, "must be in [0, 1)")
        SplitConfigError.require(all(0 < b <= 100 for b in self.budgets_pct) and len(self.budgets_pct) > 0,
                                 "budgets_pct", self.budgets_pct, "budgets are percentages in (0, 100]")
        SplitConfigError.require(self.sampling in ("uniform", "consecutive"), "sampling", self.sampling,
                                 "must be 'uniform' or 'consecutive'")


@dataclass(frozen=True)
class TrainingSplit:
    """Which frames train, which validate, and which train frames each budget labels."""

    seed: int
    sampling: str
    train_scenes: tuple[str, ...]
    val_scenes: tuple[str, ...]
    train_frames: tuple[FrameRef, ...]
    val_frames: tuple[FrameRef, ...]
    labelled: dict[str, tuple[FrameRef, ...]] = field(default_factory=dict)

    def unlabelled(self, budget: str) -> tuple[FrameRef, ...]:
        """Train frames the budget does not label (what self-training labels)."""
        have = set(self.labelled[budget])
        return tuple(r for r in self.train_frames if r not in have)

    def role(self, ref: FrameRef, budget: str) -> str:
        """"labelled", "unlabelled", "val" or "unused" for a frame under one budget."""
        if ref in set(self.val_frames):
            return "val"
        if ref in set(self.labelled.get(budget, ())):
            return "labelled"
        return "unlabelled" if ref in set(self.train_frames) else "unused"

    def to_dict(self) -> dict[str, Any]:
        return {"seed": self.seed, "sampling": self.sampling, "train_scenes": list(self.train_scenes),
                "val_scenes": list(self.val_scenes), "train_frames": frames_to_json(self.train_frames),
                "val_frames": frames_to_json(self.val_frames),
                "labelled": {k: frames_to_json(v) for k, v in self.labelled.items()},
                "counts": {"train": len(self.train_frames), "val": len(self.val_frames),
                           **{k: len(v) for k, v in self.labelled.items()}}}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "TrainingSplit":
        return cls(int(d["seed"]), str(d["sampling"]), tuple(d["train_scenes"]), tuple(d["val_scenes"]),
                   frames_from_json(d["train_frames"]), frames_from_json(d["val_frames"]),
                   {k: frames_from_json(v) for k, v in d["labelled"].items()})


def frames_to_json(frames: Sequence[FrameRef]) -> dict[str, list[int]]:
    """{scene: [keyframe indices]} in the given order (the train.json "frames" layout)."""
    out: dict[str, list[int]] = {}
    for ref in frames:
        out.setdefault(ref.scene, []).append(ref.frame)
    return out


def frames_from_json(doc: Mapping[str, Sequence[int]]) -> tuple[FrameRef, ...]:
    return tuple(FrameRef(scene, int(i)) for scene, indices in doc.items() for i in indices)


def make_split(frames_per_scene: Mapping[str, int], config: SplitConfig) -> TrainingSplit:
    """Split scenes (name -> keyframe count) into train and val and sample every budget.

    Raises:
        TrainingDataError: no val scene, no train scene, an unknown scene named, or a budget
            that labels no frame (the message names the budget and the train frame count).
    """
    scenes = sorted(frames_per_scene)
    unknown = sorted((set(config.val_scenes) | set(config.train_scenes)) - set(scenes))
    if unknown:
        raise TrainingDataError(f"split: scenes {unknown} are not registered (registered: {', '.join(scenes) or 'none'})")
    rng = np.random.default_rng(config.seed)
    if config.val_scenes:
        val = sorted(config.val_scenes)
    else:
        n_val = math.ceil(config.val_fraction * len(scenes)) if config.val_fraction > 0 else 0
        val = sorted(str(s) for s in rng.permutation(scenes)[:n_val])
    if not val:
        raise TrainingDataError(f"split: no validation scene (val_fraction {config.val_fraction}, {len(scenes)} scenes); "
                                "detector_eval needs at least one")
    train = sorted(config.train_scenes) if config.train_scenes else [s for s in scenes if s not in val]
    overlap = sorted(set(train) & set(val))
    if overlap:
        raise TrainingDataError(f"split: scenes {overlap} are both train and val")
    if not train:
        raise TrainingDataError(f"split: no training scene left ({len(scenes)} scenes, {len(val)} for validation)")
    train_frames = tuple(FrameRef(s, i) for s in train for i in range(frames_per_scene[s]))
    val_frames = tuple(FrameRef(s, i) for s in val for i in range(frames_per_scene[s]))
    order = rng.permutation(len(train_frames))
    start = int(rng.integers(len(train_frames)))
    labelled = {}
    for pct in sorted(config.budgets_pct):
        k = int(round(pct / 100 * len(train_frames)))
        if k == 0:
            raise TrainingDataError(f"split: budget {budget_name(pct)} labels 0 of the {len(train_frames)} train frames; "
                                    f"it needs at least {math.ceil(50 / pct)} frames, or a larger budget")
        if config.sampling == "uniform":
            chosen = [train_frames[i] for i in order[:k]]
        else:
            chosen = [train_frames[(start + j) % len(train_frames)] for j in range(k)]
        labelled[budget_name(pct)] = tuple(sorted(chosen))
    return TrainingSplit(config.seed, config.sampling, tuple(train), tuple(val), train_frames, val_frames, labelled)
