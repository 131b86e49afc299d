"""The GPU path of the 2D stage, measured: GroundingDINO-T, OWLv2-B/16, SAM ViT-B and ViT-H at their
real sizes with random weights (timing needs no trained weights), per 6-camera keyframe.

Each model is built from its transformers config (the architecture of IDEA-Research/grounding-dino-tiny,
google/owlv2-base-patch16-ensemble, facebook/sam-vit-base, facebook/sam-vit-huge), saved with a matching
processor to a temporary weights directory and loaded back through the project's resources
(Detector2D / Segmenter -> GroundingDinoDetector, Owlv2Detector, SamSegmenter) with HF_HUB_OFFLINE=1,
so the timed path is the user's path: resize, processor, one batched forward (bf16/fp16 autocast on
CUDA), threshold, class-wise NMS; SAM: one image embedding per image, all its box prompts in one
mask-decoder call, masks upsampled to 1600x900.

Stages per keyframe: detector = detect() of the 6 cameras in one call (batch 6) and, on CUDA, of two
keyframes in one call (batch 12, as Detector2D.batch_size=12 sends them); SAM = 6 x segment() of one
image with `--boxes` boxes, split into the image embedding and the decoder call of all boxes.
Warm-up call excluded, torch.cuda.synchronize around every timed region, best of `--repeats`.

    python bench/bench_2d_models.py [--device auto|cpu|cuda] [--models gdino,owlv2,sam-b,sam-h]
                                    [--repeats 3] [--boxes 20] [--quick] [--tiny]

--quick: 1 image per model (keyframe figures = 6 x the image figure), 1 repeat, no warm-up on CPU, no
batch 12: the full real-size CPU run in a few minutes. --tiny: tiny configs (a smoke run, not figures).
Uses the real nuScenes keyframe of ../shared/data when present, else 6 synthetic 1600x900 images.
Writes bench/results/labeling_2d_models_<device>.json (not with --tiny).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import write_results  # noqa: E402
from tests.labeling2d import _tiny_models as tiny_models  # noqa: E402
from cm3d_pipeline.labeling.detectors import CameraView  # noqa: E402
from cm3d_pipeline.labeling.detectors.base import resize_for_detection  # noqa: E402
from cm3d_pipeline.labeling.detectors.hf_loading import inference_autocast  # noqa: E402
from cm3d_pipeline.sensors.records import CameraInfo  # noqa: E402

SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "data" / "nuscenes-scene0061-kf0"
MODELS = ("gdino", "owlv2", "sam-b", "sam-h")
DETECTORS = {"gdino": "grounding-dino", "owlv2": "owlv2"}  # bench name -> Detector2D backend
SEGMENTERS = ("sam-b", "sam-h")
CAMERAS = 6
DESCRIPTION = {
    "gdino": "GroundingDINO-T (Swin-T 96/[2,2,6,2] + BERT-base, d_model 256, 6+6 layers, 900 queries), 800/1333 px input",
    "owlv2": "OWLv2-B/16 (CLIP ViT-B/16 at 960x960 + 12-layer text tower, 16 tokens per query)",
    "sam-b": "SAM ViT-B (hidden 768, depth 12, heads 12, global attn [2,5,8,11]), 1024 px input",
    "sam-h": "SAM ViT-H (hidden 1280, depth 32, heads 16, global attn [7,15,23,31]), 1024 px input",
}


# --------------------------------------------------------------------------------------------------
# Building random-weight models as users' weights directories


def _build_grounding_dino(out: Path, device: str) -> None:
    """GroundingDINO-T: the config of IDEA-Research/grounding-dino-tiny (= GroundingDinoConfig defaults:
    Swin-T backbone, BERT-base text encoder, vocab 30522). The tokenizer is a word-level BERT
    tokenizer over the prompt words (one token per word, as bert-base-uncased gives for these words)."""
    import torch
    from transformers import (BertConfig, GroundingDinoConfig, GroundingDinoForObjectDetection, GroundingDinoImageProcessor,
                              GroundingDinoProcessor, SwinConfig)

    backbone = SwinConfig(embed_dim=96, depths=[2, 2, 6, 2], num_heads=[3, 6, 12, 24], window_size=7, patch_size=4,
                          mlp_ratio=4.0, out_features=["stage2", "stage3", "stage4"])
    text = BertConfig(vocab_size=30522, hidden_size=768, num_hidden_layers=12, num_attention_heads=12, intermediate_size=3072,
                      max_position_embeddings=512, type_vocab_size=2)
    config = GroundingDinoConfig(backbone_config=backbone, text_config=text, d_model=256, num_queries=900, max_text_len=256,
                                 encoder_layers=6, decoder_layers=6, encoder_ffn_dim=2048, decoder_ffn_dim=2048,
                                 encoder_attention_heads=8, decoder_attention_heads=8, encoder_n_points=4, decoder_n_points=4,
                                 num_feature_levels=4, two_stage=True)
    image_processor = GroundingDinoImageProcessor(size={"shortest_edge": 800, "longest_edge": 1333})
    with torch.device(device):
        model = GroundingDinoForObjectDetection(config).eval()
    model.save_pretrained(out)
    GroundingDinoProcessor(image_processor=image_processor, tokenizer=tiny_models.prompt_word_tokenizer()).save_pretrained(out)


def _build_owlv2(out: Path, device: str) -> None:
    """OWLv2-B/16: Owlv2Config defaults (CLIP B/16 towers, projection 512) at 960x960, as
    google/owlv2-base-patch16-ensemble. Character-level CLIP tokenizer (queries are padded to the
    16 positions anyway, so the text tower's cost is that of the real tokenizer)."""
    import torch
    from transformers import Owlv2Config, Owlv2ForObjectDetection, Owlv2ImageProcessor, Owlv2Processor

    tokenizer, _ = tiny_models.char_clip_tokenizer(out)
    config = Owlv2Config(
        text_config=dict(vocab_size=49408, hidden_size=512, intermediate_size=2048, num_hidden_layers=12, num_attention_heads=8,
                         max_position_embeddings=16, bos_token_id=1, eos_token_id=2, pad_token_id=0),
        vision_config=dict(hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12, image_size=960,
                           patch_size=16),
        projection_dim=512)
    with torch.device(device):
        model = Owlv2ForObjectDetection(config).eval()
    model.save_pretrained(out)
    Owlv2Processor(image_processor=Owlv2ImageProcessor(size={"height": 960, "width": 960}), tokenizer=tokenizer).save_pretrained(out)


def _sam_vision(name: str) -> dict:
    if name == "sam-b":  # facebook/sam-vit-base (= SamVisionConfig defaults)
        return dict(hidden_size=768, num_hidden_layers=12, num_attention_heads=12, global_attn_indexes=[2, 5, 8, 11], mlp_dim=3072,
                    image_size=1024, patch_size=16, window_size=14, output_channels=256)
    return dict(hidden_size=1280, num_hidden_layers=32, num_attention_heads=16, global_attn_indexes=[7, 15, 23, 31], mlp_dim=5120,
                image_size=1024, patch_size=16, window_size=14, output_channels=256)  # facebook/sam-vit-huge


def _build_sam(name: str, out: Path, device: str) -> None:
    """SAM ViT-B / ViT-H: SamConfig with the vision config of facebook/sam-vit-base / sam-vit-huge,
    default prompt encoder and mask decoder, SamProcessor at 1024 px."""
    import torch
    from transformers import SamConfig, SamImageProcessor, SamModel, SamProcessor

    with torch.device(device):
        model = SamModel(SamConfig(vision_config=_sam_vision(name))).eval()
    model.save_pretrained(out)
    SamProcessor(image_processor=SamImageProcessor(size={"longest_edge": 1024}, pad_size={"height": 1024, "width": 1024})).save_pretrained(out)


def build_weights(name: str, out: Path, *, tiny: bool = False, device: str = "cpu") -> Path:
    """A random-weight model `name` (one of MODELS) saved as a weights directory at `out`.

    Args:
        tiny: the tests' tiny models (tests/labeling2d/_tiny_models.py; smoke runs) instead of the
            real architectures' sizes.
        device: where the random weights are initialised (cuda is much faster for ViT-H; tiny: cpu).
    """
    import torch

    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; choose from {', '.join(MODELS)}")
    if tiny:
        builder = {"gdino": tiny_models.build_grounding_dino, "owlv2": tiny_models.build_owlv2}.get(name, tiny_models.build_sam)
        return builder(out)
    torch.manual_seed(0)
    if name == "gdino":
        _build_grounding_dino(out, device)
    elif name == "owlv2":
        _build_owlv2(out, device)
    else:
        _build_sam(name, out, device)
    gc.collect()  # free the built model (reference cycles) before it is loaded back
    if device.startswith("cuda"):
        torch.cuda.empty_cache()
    return out


# --------------------------------------------------------------------------------------------------
# Inputs


def keyframe_views(*, use_sample: bool = True, size: tuple[int, int] = (1600, 900)) -> tuple[list[CameraView], str]:
    """The 6 camera views of the real nuScenes keyframe when present, else 6 synthetic images of `size`."""
    if use_sample and SAMPLE.is_dir():
        from cm3d_pipeline.importers.nusc_sample import import_nusc_sample
        from cm3d_pipeline.labeling.detectors import camera_views
        from cm3d_pipeline.sensors import SceneLog

        with tempfile.TemporaryDirectory() as tmp:
            log_path = import_nusc_sample(SAMPLE, tmp, scene_name="scene-0061")[0].path
            with SceneLog(log_path) as log:
                views = camera_views(log, 0)
        w, h = views[0].size
        return views, f"nuScenes scene-0061 keyframe 0, {len(views)} cameras, {w}x{h}"
    w, h = size
    rng = np.random.default_rng(0)
    K = np.array([[0.8 * w, 0, w / 2], [0, 0.8 * w, h / 2], [0, 0, 1]], dtype=np.float64)
    views = []
    for i in range(CAMERAS):
        image = cv2_blur(rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
        views.append(CameraView("bench", 0, f"CAM_{i}", image, CameraInfo(f"CAM_{i}", w, h, K, np.eye(4)), np.eye(4)))
    return views, f"synthetic, {CAMERAS} cameras, {w}x{h}"


def cv2_blur(image: np.ndarray) -> np.ndarray:
    """Smooth noise a little (closer to image statistics than white noise; the cost is the same)."""
    import cv2

    return cv2.GaussianBlur(image, (0, 0), 3)


def sam_boxes(width: int, height: int, n: int, seed: int = 0) -> np.ndarray:
    """n deterministic boxes of 20-400 px spread over a width x height image."""
    rng = np.random.default_rng(seed)
    wh = rng.uniform(20, 400, (n, 2)) * [1.0, 0.6]
    xy = rng.uniform(0, 1, (n, 2)) * ([width, height] - wh)
    return np.hstack([xy, xy + wh])


# --------------------------------------------------------------------------------------------------
# Timing


def _sync(device: str) -> None:
    if str(device).startswith("cuda"):
        import torch

        torch.cuda.synchronize()


def time_ms(fn: Callable[[], Any], *, device: str, repeats: int, warmup: bool) -> tuple[dict, Any]:
    """Best and median wall time (ms) of `repeats` calls of fn, synchronised on CUDA, after one
    untimed warm-up call when `warmup`; and what the last call returned."""
    if warmup:
        fn()
    times, result = [], None
    for _ in range(max(1, repeats)):
        _sync(device)
        start = time.perf_counter()
        result = fn()
        _sync(device)
        times.append(1000 * (time.perf_counter() - start))
    return {"best": round(min(times), 1), "median": round(float(np.median(times)), 1), "repeats": len(times)}, result


def _describe(name: str, model: Any) -> str:
    """The architecture's description, or "tiny config" when the model is far smaller than it."""
    return DESCRIPTION[name] if _params_m(model) >= 50 else f"tiny config of {name} (not the real size)"


def _params_m(model: Any) -> float:
    return round(sum(p.numel() for p in model.parameters()) / 1e6, 1)


def _peak_memory(device: str) -> dict:
    if not str(device).startswith("cuda"):
        return {}
    import torch

    return {"peak_gpu_memory_gib": round(torch.cuda.max_memory_allocated() / 2**30, 2)}


def _reset_peak(device: str) -> None:
    if str(device).startswith("cuda"):
        import torch

        torch.cuda.reset_peak_memory_stats()


def _is_oom(exc: BaseException) -> bool:
    return "out of memory" in str(exc).lower()


def time_detector(name: str, weights: Path, views: list[CameraView], *, device: str, repeats: int, quick: bool,
                  warmup: bool, batch12: bool) -> dict:
    """ms per keyframe of one detector through Detector2D (defaults: resize 1024x576, threshold 0.10, NMS 0.75)."""
    from resources.models import Detector2D

    det = Detector2D(backend=DETECTORS[name], weights=str(weights), device=device).get()
    n = 1 if quick else len(views)
    batch = views[:n]
    _reset_peak(device)
    t, found = time_ms(lambda: det.detect(batch), device=device, repeats=repeats, warmup=warmup)
    boxes = sum(len(d) for d in found)
    rgb = [np.ascontiguousarray(resize_for_detection(batch[0].image, det.resize)[0][..., ::-1])]
    if name == "gdino":
        def pre() -> Any:
            return det.processor(images=rgb, text=[det.text], return_tensors="pt")
    else:
        max_len = int(det.model.config.text_config.max_position_embeddings)

        def pre() -> Any:
            return det.processor(text=[list(det.prompts.phrases)], images=rgb, return_tensors="pt", padding="max_length",
                                 truncation=True, max_length=max_len)
    t_pre, _ = time_ms(pre, device="cpu", repeats=max(1, min(repeats, 3)), warmup=False)  # CPU-side preprocessing of one image
    out = {"model": _describe(name, det.model), "params_M": _params_m(det.model), "images_per_call": n,
           "ms_per_image": round(t["best"] / n, 1), "ms_per_keyframe": round(t["best"] * CAMERAS / n, 1),
           "ms_per_call": t, "processor_ms_per_image": t_pre["best"], "boxes_after_nms_per_image": round(boxes / n, 1),
           **_peak_memory(device)}
    if n != CAMERAS:
        out["ms_per_keyframe_note"] = f"{CAMERAS}/{n} x the ms of a call of {n} image(s)" + (" (--quick)" if quick else "")
    if batch12 and not quick:
        two = list(views) + list(views)  # two keyframes in one call, as Detector2D(batch_size=12) sends them
        try:
            _reset_peak(device)
            t12, _ = time_ms(lambda: det.detect(two), device=device, repeats=repeats, warmup=warmup)
            out["batch12"] = {"images_per_call": len(two), "ms_per_call": t12, "ms_per_keyframe": round(t12["best"] / 2, 1),
                              **_peak_memory(device)}
        except RuntimeError as exc:  # torch.cuda.OutOfMemoryError is a RuntimeError
            if not _is_oom(exc):
                raise
            out["batch12"] = {"error": "out of memory"}
    del det
    return out


def time_segmenter(name: str, weights: Path, views: list[CameraView], *, device: str, repeats: int, warmup: bool,
                   boxes: int) -> dict:
    """SAM through Segmenter: segment() of one image with `boxes` boxes (end to end), its image
    embedding alone and its mask-decoder call of all boxes alone."""
    import torch

    from resources.models import Segmenter

    seg = Segmenter(backend="sam", weights=str(weights), device=device).get()
    view = views[0]
    w, h = view.size
    b = sam_boxes(w, h, boxes)
    _reset_peak(device)
    total, _ = time_ms(lambda: seg.segment(view.image, b), device=device, repeats=repeats, warmup=warmup)
    rgb = np.ascontiguousarray(view.image[..., ::-1])
    with torch.inference_mode():
        inputs = seg.processor(images=rgb, input_boxes=[b.tolist()], return_tensors="pt")
        pixels = inputs["pixel_values"].to(seg.device)
        prompt = inputs["input_boxes"].to(seg.device)

        def embed() -> Any:
            with inference_autocast(seg.device):
                return seg.model.get_image_embeddings(pixels)

        t_embed, embeddings = time_ms(embed, device=device, repeats=repeats, warmup=warmup)

        def decode() -> Any:
            with inference_autocast(seg.device):
                return seg.model(image_embeddings=embeddings, input_boxes=prompt, multimask_output=False)

        t_decode, _ = time_ms(decode, device=device, repeats=repeats, warmup=True)  # cheap: always warmed up
    per_image = total["best"]
    out = {"model": _describe(name, seg.model), "params_M": _params_m(seg.model), "boxes_per_image": boxes,
           "boxes_per_decoder_call": min(boxes, seg.boxes_per_batch),
           "embedding_ms_per_image": t_embed["best"], "decoder_ms_per_image": t_decode["best"],
           "decoder_ms_per_box": round(t_decode["best"] / boxes, 2), "segment_ms_per_image": per_image,
           "other_ms_per_image": round(max(0.0, per_image - t_embed["best"] - t_decode["best"]), 1),
           "ms_per_keyframe": round(per_image * CAMERAS, 1), "segment_ms": total, **_peak_memory(device)}
    out["ms_per_keyframe_note"] = f"{CAMERAS} x segment() of one {w}x{h} image with {boxes} boxes"
    del seg
    return out


def device_facts(device: str) -> dict:
    """The device, the card (or CPU) name, and the autocast dtype the backends use there."""
    import torch
    import transformers

    ctx = inference_autocast(device)
    autocast = str(getattr(ctx, "fast_dtype", "")).replace("torch.", "") if hasattr(ctx, "fast_dtype") else "off"
    if str(device).startswith("cuda"):
        card = torch.cuda.get_device_name(torch.device(device))
    else:
        card = _cpu_name()
    return {"device": device, "card": card, "autocast": autocast, "torch": torch.__version__, "transformers": transformers.__version__,
            "torch_threads": torch.get_num_threads(), "cpu_count": os.cpu_count(), "platform": platform.platform()}


def _load_1m() -> float | None:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return f"{line.split(':', 1)[1].strip()} ({os.cpu_count()} cores visible)"
    except OSError:
        pass
    return f"{platform.processor() or 'cpu'} ({os.cpu_count()} cores visible)"


def run(models: Sequence[str] = MODELS, *, device: str = "auto", repeats: int = 3, quick: bool = False, tiny: bool = False,
        boxes: int = 20, views: list[CameraView] | None = None, data: str = "", work_dir: Path | None = None,
        log: Callable[[str], None] = print) -> dict:
    """Build, load and time each model; the figures as a dict (see the module docstring).

    Args:
        models: subset of MODELS.
        device: "auto" (cuda when present), "cpu", "cuda".
        quick: 1 image per model, 1 repeat, no warm-up on CPU, no batch 12.
        tiny: tiny configs instead of the real sizes (tests, smoke runs).
        views: the keyframe's camera views (default: keyframe_views()).
        work_dir: where the temporary weights directories go (default: a temporary directory).
    """
    import torch

    from cm3d_pipeline.labeling.detectors.hf_loading import resolve_device

    unknown = [m for m in models if m not in MODELS]
    if unknown:
        raise ValueError(f"unknown model(s) {unknown}; choose from {', '.join(MODELS)}")
    device = resolve_device(device)
    cuda = device.startswith("cuda")
    if quick:
        repeats = 1
    warmup = cuda or not quick
    if views is None:
        views, data = keyframe_views()
    facts = device_facts(device)
    load_start = _load_1m()  # other work on the machine slows CPU figures: recorded with them
    log(f"device {device}: {facts['card']}; autocast {facts['autocast']}; torch {facts['torch']}, transformers {facts['transformers']}")
    stages: dict[str, dict] = {}
    # Random weights give denormals that slow CPU kernels ~10x (trained weights do not): flush them
    # for the run, restore after (it changes the FPU mode of the whole process).
    flushed = (not cuda) and torch.set_flush_denormal(True)
    try:
        with tempfile.TemporaryDirectory(dir=work_dir) as tmp:
            for name in models:
                started = time.perf_counter()
                weights = build_weights(name, Path(tmp) / name, tiny=tiny, device=device)
                built = time.perf_counter() - started
                if name in DETECTORS:
                    fig = time_detector(name, weights, views, device=device, repeats=repeats, quick=quick, warmup=warmup, batch12=cuda)
                else:
                    fig = time_segmenter(name, weights, views, device=device, repeats=repeats, warmup=warmup, boxes=boxes)
                fig["build_and_save_s"] = round(built, 1)
                fig["stage_s"] = round(time.perf_counter() - started, 1)
                stages[name] = fig
                log(_stage_line(name, fig))
                for path in sorted(weights.glob("*"), reverse=True):
                    path.unlink()
                gc.collect()
                if cuda:
                    torch.cuda.empty_cache()
    finally:
        if flushed:
            torch.set_flush_denormal(False)
    totals = {f"{d} + {s}": round(stages[d]["ms_per_keyframe"] + stages[s]["ms_per_keyframe"], 1)
              for d in stages if d in DETECTORS for s in stages if s in SEGMENTERS}
    return {"what": "2D-stage models at real sizes, random weights, through the project's backends" if not tiny
            else "TINY configs (smoke run, not figures)",
            **facts, "sizes": "tiny" if tiny else "real", "data": data or f"{len(views)} views", "quick": quick,
            "warmup_excluded": warmup, "repeats": repeats, "load_average_1m": {"start": load_start, "end": _load_1m()}, "flush_denormal": bool(flushed), "cameras_per_keyframe": CAMERAS,
            "stages": stages, "total_ms_per_keyframe": totals,
            "note": "2D stage only (detector + segmenter); the 3D stages of the labeling DAG are in labeling_3d.json"}


def _stage_line(name: str, fig: dict) -> str:
    if name in DETECTORS:
        extra = f", batch 12: {fig['batch12'].get('ms_per_keyframe', fig['batch12'].get('error'))} ms/keyframe" if "batch12" in fig else ""
        return (f"{name:6s} {fig['params_M']:7.1f} M params  {fig['ms_per_image']:9.1f} ms/image  {fig['ms_per_keyframe']:9.1f} ms/keyframe"
                f" (batch {fig['images_per_call']}{extra}; processor {fig['processor_ms_per_image']} ms/image)")
    return (f"{name:6s} {fig['params_M']:7.1f} M params  embedding {fig['embedding_ms_per_image']:.1f} ms/image, decoder "
            f"{fig['decoder_ms_per_image']:.1f} ms for {fig['boxes_per_image']} boxes, segment() {fig['segment_ms_per_image']:.1f} ms/image"
            f"  {fig['ms_per_keyframe']:9.1f} ms/keyframe")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda (default auto)")
    parser.add_argument("--models", default=",".join(MODELS), help=f"comma-separated subset of {','.join(MODELS)}")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--boxes", type=int, default=20, help="box prompts per image for SAM (default 20)")
    parser.add_argument("--quick", action="store_true", help="1 image per model, 1 repeat (the real-size CPU run in minutes)")
    parser.add_argument("--tiny", action="store_true", help="tiny configs: a smoke run, writes no results")
    parser.add_argument("--synthetic", action="store_true", help="6 synthetic 1600x900 images even when the nuScenes keyframe is present")
    args = parser.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # weights are local directories; never reach for the hub
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    views, data = keyframe_views(use_sample=not args.synthetic)
    started = time.perf_counter()
    figures = run(models, device=args.device, repeats=args.repeats, quick=args.quick, tiny=args.tiny, boxes=args.boxes,
                  views=views, data=data)
    figures["wall_s"] = round(time.perf_counter() - started, 1)
    print("total ms per keyframe (detector + segmenter):", json.dumps(figures["total_ms_per_keyframe"]))
    if args.tiny:
        print(json.dumps(figures, indent=2))
        return
    device = "cuda" if figures["device"].startswith("cuda") else "cpu"
    path = write_results(f"labeling_2d_models_{device}", figures)
    print(f"wrote {path} ({figures['wall_s']} s)")


if __name__ == "__main__":
    main()
