"""The SAM3D BEV backend (`bev.backend: sam`) on a tiny random-weight SAM loaded offline from disk.

The SAM is built by tests/labeling2d/_tiny_models.py (the same one the box-prompted path uses) and
loaded the way users load theirs: `Segmenter(backend="sam", weights=dir)` / `SamSegmenter(dir)`.
Random weights give arbitrary masks, so the BEV tests set the mask and rectangle filters to pass
everything and check plumbing, shapes and the boxes' source, not their quality.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import dagster as dg
import numpy as np
import pytest

pytest.importorskip("transformers")

from assets.lifting import bev_boxes as bev_boxes_asset  # noqa: E402
from assets.lifting import lidar_sweeps  # noqa: E402
from assets.partitions import register_scene_partitions, scene_frame_range_tags  # noqa: E402
from assets.scenes import scene_manifest  # noqa: E402
from cm3d_pipeline.boxes import BOX_SCHEMA  # noqa: E402
from cm3d_pipeline.labeling.bev import _mask_nms, bev_boxes, render_bev  # noqa: E402
from cm3d_pipeline.labeling.config import BevConfig, LabelingConfigError  # noqa: E402
from cm3d_pipeline.labeling.segmenters.sam import SamSegmenter  # noqa: E402
from cm3d_pipeline.labelstore import LabelStore  # noqa: E402
from resources import LabelStoreIOManager, LabelStoreRoot, SensorLogStore  # noqa: E402
from resources.labeling import LabelingSettings  # noqa: E402
from resources.models import Segmenter  # noqa: E402
from tests.labeling2d import _tiny_models  # noqa: E402

SCENE = "synth-3d"
# Filters open wide: random-weight masks are arbitrary (IoU ~1e-3, stability 0, any shape).
OPEN_FILTERS = {"min_predicted_iou": 0.0, "min_stability": 0.0, "min_area_m2": 0.0, "max_area_m2": 1e6,
                "min_aspect": 1.0, "max_aspect": 1e6, "min_height_m": 0.0}
# A 120 x 120 px image (30 m at 0.5 m cells) and a 6 x 6 prompt grid keep the tiny SAM fast.
SMALL_BEV = {"range_m": 30.0, "cell_m": 0.5, "grid_size": 6}
QUIET = {"loggers": {"console": {"config": {"log_level": "WARNING"}}}}


@pytest.fixture(autouse=True)
def offline(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """The tiny model's kernels are too small to split: with two threads on a busy 2-core machine
    they spin-wait (seconds instead of tenths); one thread in this module only."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def sam_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _tiny_models.build_sam(tmp_path_factory.mktemp("tiny_sam3d") / "sam")


@pytest.fixture(scope="module")
def sam(sam_dir: Path) -> SamSegmenter:
    return SamSegmenter(str(sam_dir), device="cpu", points_per_batch=64)


def _image(h: int = 90, w: int = 120) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 255, (h, w, 3), dtype=np.uint8)


def _sharpen(segmenter: SamSegmenter, factor: float) -> SamSegmenter:
    """Scale the mask logits (the hypernetwork outputs) so thresholds at +-1 cut random masks."""
    import torch

    with torch.no_grad():
        for mlp in segmenter.model.mask_decoder.output_hypernetworks_mlps:
            mlp.proj_out.weight.mul_(factor)
            mlp.proj_out.bias.mul_(factor)
    return segmenter


def _reference(segmenter: SamSegmenter, image_rgb: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, ...]:
    """The plain transformers path: one forward with pixel_values and every point, all candidates upsampled."""
    import torch

    inputs = segmenter.processor(images=image_rgb, input_points=[points[:, None, :].tolist()],
                                 input_labels=[[[1]] * len(points)], return_tensors="pt")
    with torch.inference_mode():
        out = segmenter.model(pixel_values=inputs["pixel_values"], input_points=inputs["input_points"].float(),
                              input_labels=inputs["input_labels"], multimask_output=True)
    logits = segmenter.processor.post_process_masks(out.pred_masks, inputs["original_sizes"], inputs["reshaped_input_sizes"],
                                                    binarize=False)[0].numpy()  # (P, 3, H, W)
    scores = out.iou_scores[0].numpy()
    best = scores.argmax(1)
    chosen = logits[np.arange(len(points)), best]
    loose = (chosen > -1).sum((1, 2))
    stability = np.where(loose > 0, (chosen > 1).sum((1, 2)) / np.maximum(loose, 1), 0.0)
    return chosen > 0, scores[np.arange(len(points)), best], stability


def test_segment_points_shapes_dtypes_and_image_size(sam: SamSegmenter) -> None:
    image = _image()
    points = np.array([[10.0, 20.0], [60.5, 45.0], [119.0, 89.0], [0.0, 0.0], [30.0, 70.0]])
    masks, iou, stability = sam.segment_points(image, points)
    assert masks.shape == (5, 90, 120) and masks.dtype == bool
    assert iou.shape == stability.shape == (5,) and iou.dtype == stability.dtype == np.float32
    assert np.isfinite(iou).all() and ((stability >= 0) & (stability <= 1)).all()
    assert masks.any((1, 2)).all()  # random logits straddle 0: every mask has pixels
    empty = sam.segment_points(image, np.zeros((0, 2)))
    assert empty[0].shape == (0, 90, 120) and empty[1].shape == empty[2].shape == (0,)


def test_segment_points_matches_the_plain_model_call_in_any_chunking(sam_dir: Path) -> None:
    sharp = _sharpen(SamSegmenter(str(sam_dir), device="cpu", points_per_batch=3), 1e6)
    image, points = _image(), np.random.default_rng(1).uniform([0, 0], [120, 90], (7, 2))
    masks, iou, stability = sharp.segment_points(image, points)  # chunks of 3, 3, 1
    ref_masks, ref_iou, ref_stability = _reference(sharp, image, points)
    assert 0 < stability.min() and stability.max() < 1  # the +-1 thresholds now cut the masks
    sharp.points_per_batch = 64
    one = sharp.segment_points(image, points)  # one chunk
    # Equal up to float rounding (batch size changes the kernels): at logit 0 for masks, ~1e-9 for IoU.
    for got in ((masks, iou, stability), one):
        np.testing.assert_allclose(got[1], ref_iou, atol=1e-6)
        np.testing.assert_allclose(got[2], ref_stability, atol=1e-3)
        assert (got[0] != ref_masks).mean() < 1e-3


def test_the_resource_builds_the_point_prompt_segmenter(sam_dir: Path) -> None:
    model = Segmenter(backend="sam", weights=str(sam_dir), device="cpu", sam_points_per_batch=5).get()
    assert isinstance(model, SamSegmenter) and model.points_per_batch == 5 and model.boxes_per_batch == 64


def test_the_sam_resource_checks_at_step_start_and_loads_on_first_use(sam_dir: Path, tmp_path: Path) -> None:
    from cm3d_pipeline.labeling.detectors.errors import ModelWeightsError

    resource = Segmenter(backend="sam", weights=str(sam_dir), device="cpu")
    resource.setup_for_execution(dg.build_init_resource_context())
    assert resource._model is None  # a bev_boxes step with the components backend never loads SAM
    assert isinstance(resource.get(), SamSegmenter)
    with pytest.raises(ModelWeightsError):  # a missing weights directory still fails before any frame
        Segmenter(backend="sam", weights=str(tmp_path / "nowhere")).setup_for_execution(dg.build_init_resource_context())


def _scene_points() -> np.ndarray:
    """Flat ground at z = -1.8 plus a 14 x 6 x 1.5 m block at (10, 5), LiDAR frame: it covers the
    prompts at (5, 5) and (15, 5) m of the 6 x 6 grid (every 10 m from -25 m)."""
    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(-30, 30, (8000, 2)), np.full(8000, -1.8), rng.uniform(0, 50, 8000)]
    block = np.c_[rng.uniform([3.0, 2.0, -1.8], [17.0, 8.0, -0.3], (6000, 3)), rng.uniform(0, 100, 6000)]
    return np.concatenate([ground, block]).astype(np.float32)


class _Recording:
    """Passes point prompts to the real SAM (or replays its last answer) and keeps inputs and outputs."""

    name = "recording-sam"

    def __init__(self, sam: SamSegmenter) -> None:
        self.sam, self.calls, self.replay = sam, [], False

    def segment_points(self, image_rgb: np.ndarray, points_px: np.ndarray) -> tuple[np.ndarray, ...]:
        out = self.calls[-1][2] if self.replay else self.sam.segment_points(image_rgb, points_px)
        self.calls.append((image_rgb, points_px, out))
        return out


def test_bev_boxes_with_the_sam_backend_gives_sam3d_boxes(sam: SamSegmenter) -> None:
    config = BevConfig(backend="sam", **SMALL_BEV, **OPEN_FILTERS)
    points, T = _scene_points(), np.eye(4)
    recording = _Recording(sam)
    result = bev_boxes(points, T, config, segmenter=recording, scene="s", frame=2, timestamp_ns=7)
    assert result.backend == "sam3d" and result.num_masks >= 1 and result.boxes.num_rows >= 1
    assert result.boxes.schema.equals(BOX_SCHEMA)
    rows = result.boxes.to_pylist()
    assert {r["source"] for r in rows} == {"sam3d"} and {r["class"] for r in rows} == {"object"}
    assert all(r["scene"] == "s" and r["frame"] == 2 and r["timestamp"] == 7 for r in rows)
    # The segmenter saw the RGB BEV rendering and grid prompts on its non-black pixels only.
    (image, prompts, (_, iou, _)), = recording.calls
    bev = render_bev(points, config)
    assert np.array_equal(image, bev.rgb) and 1 <= len(prompts) <= config.grid_size ** 2
    assert bev.occupied[prompts[:, 1].astype(int), prompts[:, 0].astype(int)].all()
    assert set(result.boxes.column("score").to_pylist()) <= set(iou.astype(float))  # score = predicted IoU
    # The paper's thresholds (predicted IoU >= 0.88, stability >= 0.95): no random-weight mask passes.
    recording.replay = True
    strict = bev_boxes(points, T, BevConfig(backend="sam", **SMALL_BEV), segmenter=recording)
    assert strict.boxes.num_rows == 0 and strict.reason == "no_masks"


def test_mask_nms_matches_the_full_iou_matrix() -> None:
    rng = np.random.default_rng(4)
    masks = np.zeros((40, 60, 80), bool)
    for k in range(40):
        r, c, a, b = rng.integers(0, 50), rng.integers(0, 70), rng.integers(1, 20), rng.integers(1, 20)
        masks[k, r:r + a, c:c + b] = True
    masks[5], masks[9] = masks[3], np.zeros((60, 80), bool)  # a duplicate and an empty mask
    scores = rng.random(40)
    flat = masks.reshape(40, -1).astype(np.float64)
    inter = flat @ flat.T
    iou = inter / np.maximum(flat.sum(1)[:, None] + flat.sum(1)[None, :] - inter, 1.0)
    for threshold in (0.0, 0.3, 0.7):
        expected: list[int] = []
        for i in np.argsort(-scores, kind="stable"):
            if all(iou[i, j] <= threshold for j in expected):
                expected.append(int(i))
        assert _mask_nms(masks, scores, threshold, chunk_px=500) == expected
    kept = _mask_nms(masks, np.where(np.arange(40) == 3, 2.0, scores), 0.7)
    assert kept[0] == 3 and 5 not in kept and 9 in kept  # the duplicate goes, the empty mask overlaps nothing


def _resources(logs: Path, labels: Path, segmenter: Segmenter) -> dict[str, object]:
    overrides = {"bev.backend": "sam", **{f"bev.{k}": v for k, v in {**SMALL_BEV, **OPEN_FILTERS}.items()}}
    return {"sensor_logs": SensorLogStore(log_dir=str(logs)), "io_manager": LabelStoreIOManager(label_store=LabelStoreRoot(root=str(labels))),
            "label_store": LabelStoreRoot(root=str(labels)), "labeling": LabelingSettings.from_overrides(overrides),
            "segmenter": segmenter}


def test_the_bev_boxes_asset_runs_sam3d_with_the_segmenter_resource(synth_log: Path, sam_dir: Path, tmp_path: Path) -> None:
    logs, labels = tmp_path / "logs", tmp_path / "labels"
    logs.mkdir()
    shutil.copy(synth_log, logs / f"{SCENE}.mcap")
    assets, tags = [scene_manifest, lidar_sweeps, bev_boxes_asset], scene_frame_range_tags(SCENE, 2)
    with dg.instance_for_test() as instance:
        register_scene_partitions(instance, {SCENE: 2})
        resources = _resources(logs, labels, Segmenter(backend="sam", weights=str(sam_dir), device="cpu"))
        dg.materialize([scene_manifest], instance=instance, resources=resources, partition_key=SCENE, run_config=QUIET)
        result = dg.materialize(assets, selection=[lidar_sweeps, bev_boxes_asset], instance=instance, resources=resources,
                                tags=tags, run_config=QUIET)
        meta = result.asset_materializations_for_node("bev_boxes")[0].metadata
        assert meta["backend"].value == "sam3d" and meta["boxes"].value >= 1
        store = LabelStore(labels)
        for frame in ("000", "001"):
            table = store.read("bev_boxes", SCENE, frame)
            assert table.schema.equals(BOX_SCHEMA) and set(table.column("source").to_pylist()) <= {"sam3d"}
        # Another segmenter backend cannot serve SAM3D: one line naming both settings, before any frame.
        with pytest.raises(LabelingConfigError, match=r"bev\.backend='sam'.*'box'") as failed:
            dg.materialize(assets, selection=[bev_boxes_asset], instance=instance, resources=_resources(logs, labels, Segmenter(backend="box")),
                           tags=tags, run_config=QUIET)
        assert "\n" not in str(failed.value)
