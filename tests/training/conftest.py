"""Synthetic training data written once per session: 2 scenes x 3 keyframes at 320x180, with the
ground-truth boxes stored in a label store as the `ground_truth_boxes` asset stores them."""

from __future__ import annotations

from pathlib import Path

import pytest

from cm3d_pipeline.synth.config import SynthConfig
from cm3d_pipeline.synth.generate import generate_scenes
from tests.training._data import store_ground_truth

SEED = 3


@pytest.fixture(scope="session")
def train_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder with logs/ (synth-0000, synth-0001) and labels/ground_truth_boxes; treat as read-only."""
    root = tmp_path_factory.mktemp("training")
    cfg = SynthConfig().with_overrides(num_keyframes=3, image_width=320, image_height=180)
    generate_scenes(root / "logs", 2, seed=SEED, config=cfg)
    store_ground_truth(root / "logs", root / "labels")
    return root
