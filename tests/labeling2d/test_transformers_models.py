"""GroundingDINO, OWLv2 and SAM backends on tiny random-weight models loaded offline from disk."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("transformers")

from cm3d_pipeline.classes import CLASSES  # noqa: E402
from cm3d_pipeline.errors import MissingExtraError  # noqa: E402
from cm3d_pipeline.labeling.detectors import CameraView, ModelWeightsError, box_iou  # noqa: E402
from cm3d_pipeline.labeling.detectors.prompts import load_prompt_table  # noqa: E402
from cm3d_pipeline.labeling.detectors.transformers_models import GroundingDinoDetector, Owlv2Detector  # noqa: E402
from cm3d_pipeline.labeling.segmenters.sam import SamSegmenter  # noqa: E402
from resources.models import Detector2D, Segmenter  # noqa: E402
from tests.labeling2d import _tiny_models  # noqa: E402
from tests.tiny_logs import tiny_camera  # noqa: E402


@pytest.fixture(autouse=True)
def offline(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")


@pytest.fixture(autouse=True, scope="module")
def flush_denormals():
    """Random weights produce denormals that slow CPU inference ~10x; flush them in this module only."""
    import torch

    torch.set_flush_denormal(True)
    yield
    torch.set_flush_denormal(False)


@pytest.fixture(scope="module")
def weights(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("tiny_models")
    return {"grounding-dino": _tiny_models.build_grounding_dino(root / "gdino"), "owlv2": _tiny_models.build_owlv2(root / "owlv2"),
            "sam": _tiny_models.build_sam(root / "sam")}


def _views(n: int = 2, width: int = 320, height: int = 180) -> list[CameraView]:
    rng = np.random.default_rng(0)
    return [CameraView("s", 0, f"CAM_{i}", rng.integers(0, 255, (height, width, 3), dtype=np.uint8), tiny_camera(), np.eye(4))
            for i in range(n)]


def _check(dets_list: list, views: list[CameraView], threshold: float) -> None:
    table = load_prompt_table()
    assert len(dets_list) == len(views)
    for dets, view in zip(dets_list, views):
        assert len(dets) > 0 and dets.boxes.shape == (len(dets), 4)
        assert all(table.class_of[p] == c for p, c in zip(dets.prompts, dets.classes)) and set(dets.classes) <= set(CLASSES)
        assert dets.scores.min() >= threshold and dets.scores.dtype == np.float64
        w, h = view.size
        assert dets.boxes[:, 2].max() <= w and dets.boxes[:, 3].max() <= h and (dets.boxes[:, 2:] > dets.boxes[:, :2]).all()
        for c in set(dets.classes):  # class-wise NMS across synonyms at 0.75
            b = dets.boxes[[i for i, k in enumerate(dets.classes) if k == c]]
            iou = box_iou(b, b) - np.eye(len(b))
            assert iou.max() <= 0.75


# Random-weight OWLv2 scores sit below 0.10 (its logits carry a learned negative shift).
@pytest.mark.parametrize(("cls", "threshold"), [(GroundingDinoDetector, 0.10), (Owlv2Detector, 0.0)])
def test_detector_shapes_mapping_nms_threshold(cls: type, threshold: float, weights: dict[str, Path]) -> None:
    views = _views()
    det = cls(str(weights[cls.name]), device="auto", score_threshold=threshold, resize=(256, 144))
    assert det.device == "cpu" and det.blind_classes == ()
    _check(det.detect(views), views, threshold)
    assert all(len(d) == 0 for d in cls(str(weights[cls.name]), score_threshold=1.01, resize=None).detect(views))


def test_grounding_dino_prompt_tokens_cover_each_phrase(weights: dict[str, Path]) -> None:
    det = GroundingDinoDetector(str(weights["grounding-dino"]))
    spans = det.phrase_tokens
    assert len(spans) == len(det.prompts.phrases) and all(len(s) == len(p.split()) for s, p in zip(spans, det.prompts.phrases))
    flat = np.concatenate(spans)
    assert len(flat) == len(set(flat.tolist()))


def test_resource_builds_the_same_backend(weights: dict[str, Path]) -> None:
    model = Detector2D(backend="owlv2", weights=str(weights["owlv2"]), resize_width=0).get()
    assert isinstance(model, Owlv2Detector) and model.resize is None
    assert isinstance(Segmenter(backend="sam", weights=str(weights["sam"])).get(), SamSegmenter)


def test_sam_masks(weights: dict[str, Path]) -> None:
    sam = SamSegmenter(str(weights["sam"]), boxes_per_batch=2)
    image = np.random.default_rng(0).integers(0, 255, (90, 160, 3), dtype=np.uint8)
    masks = sam.segment(image, np.array([[10, 10, 60, 50], [80, 20, 150, 85], [0, 0, 20, 20]], float))
    assert masks.shape == (3, 90, 160) and masks.dtype == bool
    assert sam.segment(image, np.zeros((0, 4))).shape == (0, 90, 160)


def test_a_model_folder_that_ships_code_is_loaded_as_data_and_its_code_never_runs(weights: dict[str, Path],
                                                                                   tmp_path: Path) -> None:
    import json
    import shutil

    hostile = Path(shutil.copytree(weights["sam"], tmp_path / "sam_with_code"))
    marker = tmp_path / "code_ran"
    (hostile / "modeling_evil.py").write_text(f"open({str(marker)!r}, 'w').write('ran')\n")
    config = json.loads((hostile / "config.json").read_text())
    config["auto_map"] = {"AutoModel": "modeling_evil.EvilModel", "AutoConfig": "modeling_evil.EvilConfig"}
    (hostile / "config.json").write_text(json.dumps(config))
    sam = SamSegmenter(str(hostile))
    image = np.zeros((90, 160, 3), np.uint8)
    assert sam.segment(image, np.array([[10, 10, 60, 50]], float)).shape == (1, 90, 160)
    assert not marker.exists()


def test_missing_and_incomplete_weights(weights: dict[str, Path], tmp_path: Path) -> None:
    with pytest.raises(ModelWeightsError, match=r"grounding-dino backend: weights directory .*nope does not exist"):
        GroundingDinoDetector(str(tmp_path / "nope"))
    partial = tmp_path / "partial"
    shutil.copytree(weights["sam"], partial)
    (partial / "model.safetensors").unlink()
    with pytest.raises(ModelWeightsError, match=r"lacks model.safetensors or"):
        SamSegmenter(str(partial))
    no_tok = tmp_path / "no_tok"
    shutil.copytree(weights["owlv2"], no_tok)
    for f in ("tokenizer.json", "vocab.json"):
        (no_tok / f).unlink()
    with pytest.raises(ModelWeightsError, match=r"lacks tokenizer.json or vocab.json"):
        Owlv2Detector(str(no_tok))
    with pytest.raises(ModelWeightsError, match="HF_HUB_OFFLINE"):
        Owlv2Detector("google/owlv2-base-patch16-ensemble")
    with pytest.raises(ModelWeightsError, match="<unset>"):
        Detector2D(backend="grounding-dino").get()


def test_missing_extra_names_the_pip_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "transformers", None)  # import transformers -> ImportError
    with pytest.raises(MissingExtraError, match=r"grounding-dino detector backend needs .*pip install 'cm3d\[transformers\]'"):
        GroundingDinoDetector("/does/not/matter")
