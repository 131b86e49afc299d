"""bench/bench_2d_models.py (the GPU-path benchmark) on tiny configs, and batching across keyframes.

The benchmark's real sizes take minutes on CPU; here its whole build -> save -> load through the
project's backends -> time path runs on tiny configs in seconds, so a broken benchmark fails here.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("transformers")

from bench import bench_2d_models as bench  # noqa: E402
from cm3d_pipeline.labeling.detectors.transformers_models import GroundingDinoDetector, Owlv2Detector  # noqa: E402


@pytest.fixture(autouse=True)
def offline(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")


@pytest.fixture(scope="module")
def small_views() -> list:
    views, _ = bench.keyframe_views(use_sample=False, size=(320, 180))
    return views


def test_benchmark_times_every_stage_on_tiny_configs(small_views: list, tmp_path: Path) -> None:
    lines: list[str] = []
    fig = bench.run(bench.MODELS, device="cpu", repeats=1, tiny=True, boxes=5, views=small_views[:3], data="small synthetic",
                    work_dir=tmp_path, log=lines.append)
    json.dumps(fig)  # what main() writes must serialise
    assert fig["device"] == "cpu" and fig["card"] and "cores" in fig["card"] and fig["autocast"] == "off"
    assert fig["sizes"] == "tiny" and fig["cameras_per_keyframe"] == 6 and set(fig["stages"]) == set(bench.MODELS)
    for name in ("gdino", "owlv2"):
        det = fig["stages"][name]
        assert det["images_per_call"] == 3 and det["ms_per_image"] > 0 and det["ms_per_keyframe"] > 0  # 3 views given: one call of 3
        assert det["ms_per_keyframe"] == pytest.approx(2 * det["ms_per_call"]["best"], abs=0.1) and det["processor_ms_per_image"] > 0
        assert "batch12" not in det  # CPU: batch 12 only on CUDA
        assert det["model"].startswith("tiny config") and 0 < det["params_M"] < 50
    for name in ("sam-b", "sam-h"):
        sam = fig["stages"][name]
        assert sam["boxes_per_image"] == 5 and sam["boxes_per_decoder_call"] == 5
        assert min(sam["embedding_ms_per_image"], sam["decoder_ms_per_image"], sam["segment_ms_per_image"]) > 0
        assert sam["ms_per_keyframe"] == pytest.approx(6 * sam["segment_ms_per_image"], abs=0.1)
    assert set(fig["total_ms_per_keyframe"]) == {"gdino + sam-b", "gdino + sam-h", "owlv2 + sam-b", "owlv2 + sam-h"}
    assert all(v > 0 for v in fig["total_ms_per_keyframe"].values())
    assert lines[0].startswith("device cpu") and len(lines) == 1 + len(bench.MODELS)
    assert not any(tmp_path.rglob("*.safetensors"))  # weights directories cleaned up


def test_quick_mode_times_one_image_and_extrapolates(small_views: list, tmp_path: Path) -> None:
    fig = bench.run(["gdino"], device="cpu", repeats=5, quick=True, tiny=True, views=small_views, work_dir=tmp_path, log=lambda s: None)
    det = fig["stages"]["gdino"]
    assert fig["quick"] and fig["repeats"] == 1 and det["images_per_call"] == 1 and det["ms_per_call"]["repeats"] == 1
    assert det["ms_per_keyframe"] == pytest.approx(6 * det["ms_per_call"]["best"], abs=0.1)
    assert fig["total_ms_per_keyframe"] == {}
    with pytest.raises(ValueError, match="unknown model"):
        bench.run(["sam-l"], device="cpu", tiny=True, views=small_views)


def test_real_size_configs_are_the_published_architectures() -> None:
    b, h = bench._sam_vision("sam-b"), bench._sam_vision("sam-h")
    assert (b["hidden_size"], b["num_hidden_layers"], b["num_attention_heads"], b["global_attn_indexes"]) == (768, 12, 12, [2, 5, 8, 11])
    assert (h["hidden_size"], h["num_hidden_layers"], h["num_attention_heads"], h["global_attn_indexes"]) == (1280, 32, 16, [7, 15, 23, 31])
    boxes = bench.sam_boxes(1600, 900, 20)
    assert boxes.shape == (20, 4) and (boxes[:, 2:] > boxes[:, :2]).all() and boxes[:, 2].max() <= 1600 and boxes[:, 3].max() <= 900


@pytest.mark.parametrize(("name", "cls", "threshold"), [("gdino", GroundingDinoDetector, 0.10), ("owlv2", Owlv2Detector, 0.0)])
def test_two_keyframes_in_one_call_match_one_keyframe_per_call(name: str, cls: type, threshold: float, small_views: list,
                                                               tmp_path: Path) -> None:
    """Detector2D(batch_size=12) sends two keyframes' 6 cameras in one forward: same boxes as 6 per call."""
    import torch

    weights = bench.build_weights(name, tmp_path / name, tiny=True)
    det = cls(str(weights), score_threshold=threshold, resize=(256, 144))
    rng = np.random.default_rng(1)
    other = [type(v)(v.scene, 1, v.camera, rng.integers(0, 255, v.image.shape, dtype=np.uint8), v.info, v.T_global_from_ego)
             for v in small_views]
    torch.set_flush_denormal(True)
    try:
        together = det.detect(small_views + other)
        apart = det.detect(small_views) + det.detect(other)
    finally:
        torch.set_flush_denormal(False)
    assert len(together) == 12 and sum(len(d) for d in together) > 0
    for a, b in zip(together, apart):
        assert a.classes == b.classes and a.prompts == b.prompts
        np.testing.assert_allclose(a.boxes, b.boxes, atol=1e-3)
        np.testing.assert_allclose(a.scores, b.scores, atol=1e-5)
