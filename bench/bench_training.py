"""Detector throughput: training frames/s and inference ms/frame per model (CenterPoint, BEVFusion,
BEVFusion-C), tiny and nuscenes presets.

Frames are synthetic keyframes read through the trainer's own FrameReader: the tiny preset takes
3 sweeps (~90k points), the nuscenes preset 10 sweeps (~300k points, nuScenes density). Per
preset and device it times: reading + augmenting + target assignment of one frame (the
DataLoader's work), one optimiser step (forward, loss, backward, clip, AdamW) on a batch of the
preset's size, and inference (forward + decode, batch 1, eval mode). The model has random
weights, so decoding is timed at its worst: every heatmap cell sits at the 0.1 prior, so the
top 1000 per task all pass the score threshold and reach NMS (a trained tiny model decodes
in ~8 ms here). On CUDA training runs with
fp16 autocast as the trainer does. Reference: pillarisation of the same points by a plain
per-point Python grouping (the tests' oracle) against the tensor-op Pillarizer. The camera models
read the keyframe's 6 images at the camera preset's size (tiny with the tiny preset, nuscenes
with the nuscenes one: 256 x 704) on top of the LiDAR, so their loading figure includes decoding,
resizing and normalising the images.
Writes bench/results/training.json. Run: python bench/bench_training.py [--device cpu|cuda|all]
[--models centerpoint,bevfusion,bevfusion-c] [--presets tiny,nuscenes] [--name training]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench._common import write_results  # noqa: E402
from cm3d_pipeline.synth.config import SynthConfig  # noqa: E402
from cm3d_pipeline.synth.generate import generate_scene  # noqa: E402
from cm3d_pipeline.training.camera_config import MODEL_KINDS, load_camera_preset  # noqa: E402
from cm3d_pipeline.training.camera_data import CameraData  # noqa: E402
from cm3d_pipeline.training.config import TrainingConfig  # noqa: E402
from cm3d_pipeline.training.dataset import TrainingDataset, collate  # noqa: E402
from cm3d_pipeline.training.decode import decode_detections  # noqa: E402
from cm3d_pipeline.training.losses import centerpoint_loss  # noqa: E402
from cm3d_pipeline.training.fusion import build_model, forward_model  # noqa: E402
from cm3d_pipeline.training.model import count_parameters  # noqa: E402
from cm3d_pipeline.training.pillars import Pillarizer  # noqa: E402
from cm3d_pipeline.training.training_set import build_training_set  # noqa: E402
from tests.training._data import reference_pillar_groups, store_ground_truth  # noqa: E402


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(fn, device: torch.device, repeats: int) -> float:
    """Median seconds of `repeats` calls after one warm-up call."""
    fn()
    _sync(device)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def bench_preset(name: str, root: Path, device: torch.device, repeats: int, kind: str = "centerpoint") -> dict:
    config = TrainingConfig.preset_config(name)
    camera = load_camera_preset("tiny" if name == "tiny" else "nuscenes") if kind != "centerpoint" else None
    data = build_training_set(root / "logs", root / "labels", "ground_truth_boxes", config, scenes=["bench"])
    cameras = CameraData(data.reader, camera) if camera is not None else None
    ref = data.frames[-1]  # the last keyframe has the preset's full number of past sweeps
    dataset = TrainingDataset([ref] * config.optim.batch_size, data.targets, data.reader, config, camera=cameras)
    load_s = _timed(lambda: dataset[(0, 1)], torch.device("cpu"), repeats)
    batch = collate([dataset[(i, 0)] for i in range(config.optim.batch_size)]).to(device)
    model = build_model(kind, config, camera, seed=0).to(device)
    opt = torch.optim.AdamW(model.parameters(), 1e-4, weight_decay=0.01)
    amp = device.type == "cuda" and config.optim.mixed_precision
    scaler = torch.amp.GradScaler("cuda", enabled=amp)

    def step() -> None:
        model.train()
        with torch.autocast("cuda", dtype=torch.float16) if amp else nullcontext():
            out = forward_model(model, kind, batch.points, batch.batch_index, batch.size, batch.camera)
        loss = centerpoint_loss(out, batch.targets, config.loss)["loss"]
        scaler.scale(loss).backward()
        scaler.unscale_(opt)
        torch.nn.utils.clip_grad_norm_(model.parameters(), config.optim.grad_clip_norm)
        scaler.step(opt)
        scaler.update()
        opt.zero_grad(set_to_none=True)

    step_s = _timed(step, device, repeats)
    plain = TrainingDataset([ref], data.targets, data.reader, config, camera=cameras, augment=False)
    one = collate([plain[0]]).to(device)  # inference input: the frame as stored, no augmentation

    model.eval()
    with torch.no_grad():
        forward_s = _timed(lambda: forward_model(model, kind, one.points, one.batch_index, 1, one.camera), device, repeats)
        out = forward_model(model, kind, one.points, one.batch_index, 1, one.camera)
        decode_s = _timed(lambda: decode_detections(out, config), device, repeats)
    pillarize_s = _timed(lambda: Pillarizer(config.grid).eval()(one.points, one.batch_index, 1), device, repeats)
    return {
        "model": kind, "camera_preset": camera.preset if camera is not None else None,
        "points_per_frame": int(len(one.points)), "sweeps": config.data.num_sweeps, "parameters": count_parameters(model),
        "grid": list(config.grid.grid_shape), "head": list(config.head_shape), "batch_size": config.optim.batch_size,
        "mixed_precision": amp,
        "train_frames_per_s": config.optim.batch_size / step_s, "train_step_s": step_s,
        "frame_loading_ms": 1000 * load_s, "inference_ms_per_frame": 1000 * (forward_s + decode_s),
        "forward_ms_per_frame": 1000 * forward_s, "decode_ms_per_frame": 1000 * decode_s,
        "pillarize_ms_per_frame": 1000 * pillarize_s,
    }


def bench_reference(root: Path) -> dict:
    """Pillarisation of one nuScenes-size frame: tensor ops vs the plain per-point grouping."""
    config = TrainingConfig.preset_config("nuscenes")
    data = build_training_set(root / "logs", root / "labels", "ground_truth_boxes", config, scenes=["bench"])
    points = data.reader.points(data.frames[-1])
    pts, index = torch.from_numpy(points), torch.zeros(len(points), dtype=torch.int64)
    ours = _timed(lambda: Pillarizer(config.grid).train()(pts, index, 1), torch.device("cpu"), 3)
    start = time.perf_counter()
    reference_pillar_groups(points, np.zeros(len(points), np.int64), config.grid)
    plain = time.perf_counter() - start
    return {"points": int(len(points)), "pillarize_ms": 1000 * ours, "plain_python_grouping_ms": 1000 * plain,
            "speedup": plain / ours}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="all", help="cpu, cuda, or all (cpu, plus cuda when available)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--models", default=",".join(MODEL_KINDS), help="comma-separated model kinds (default: all three)")
    parser.add_argument("--presets", default="tiny,nuscenes", help="comma-separated presets (default tiny,nuscenes)")
    parser.add_argument("--name", default="training", help="results file under bench/results (default training)")
    args = parser.parse_args()
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    unknown = sorted(set(models) - set(MODEL_KINDS))
    if unknown:
        parser.error(f"--models: unknown model {unknown[0]!r} (choose from {', '.join(MODEL_KINDS)})")
    devices = ["cpu", "cuda"] if args.device == "all" else [args.device]
    devices = [d for d in devices if d == "cpu" or torch.cuda.is_available()]
    figures: dict = {"torch": torch.__version__, "threads": torch.get_num_threads(), "devices": {}}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        cfg = SynthConfig().with_overrides(num_keyframes=3, image_width=320, image_height=180)
        generate_scene(root / "logs" / "bench.mcap", cfg, 5, "bench")
        store_ground_truth(root / "logs", root / "labels")
        figures["reference"] = bench_reference(root)
        r = figures["reference"]
        print(f"pillarise {r['points']} points: {r['pillarize_ms']:.1f} ms vs plain Python grouping "
              f"{r['plain_python_grouping_ms']:.0f} ms ({r['speedup']:.0f}x)")
        for dev in devices:
            device = torch.device(dev)
            name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu ({torch.get_num_threads()} threads)"
            figures["devices"][dev] = {"name": name, "presets": {}, "models": {}}
            for kind in models:
                for preset in [p.strip() for p in args.presets.split(",") if p.strip()]:
                    f = bench_preset(preset, root, device, args.repeats if device.type == "cuda" or preset == "tiny" else 2, kind)
                    if kind == "centerpoint":  # the figures earlier results files hold
                        figures["devices"][dev]["presets"][preset] = f
                    figures["devices"][dev]["models"].setdefault(kind, {})[preset] = f
                    print(f"{name:>24} {kind:>11} {preset:>8}: train {f['train_frames_per_s']:6.2f} frames/s (batch {f['batch_size']}), "
                          f"inference {f['inference_ms_per_frame']:7.1f} ms/frame (forward {f['forward_ms_per_frame']:.1f}), "
                          f"loading {f['frame_loading_ms']:6.1f} ms/frame, {f['points_per_frame']} points")
    path = write_results(args.name, figures)
    print(f"written to {path}")


if __name__ == "__main__":
    main()
