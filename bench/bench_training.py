"""Detector throughput: training frames/s and inference ms/frame, tiny and nuscenes presets.

Frames are synthetic keyframes read through the trainer's own FrameReader: the tiny preset takes
3 sweeps (~90k points), the nuscenes preset 10 sweeps (~300k points, nuScenes density). Per
preset and device it times: reading + augmenting + target assignment of one frame (the
DataLoader's work), one optimiser step (forward, loss, backward, clip, AdamW) on a batch of the
preset's size, and inference (forward + decode, batch 1, eval mode). The model has random
weights, so decoding is timed at its worst: every heatmap cell sits at the 0.1 prior, so the
top 1000 per task all pass the score threshold and reach NMS (a trained tiny model decodes
in ~8 ms here). On CUDA training runs with
fp16 autocast as the trainer does. Reference: pillarisation of the same points by a plain
per-point Python grouping (the tests' oracle) against the tensor-op Pillarizer.
Writes bench/results/training.json. Run: python bench/bench_training.py [--device cpu|cuda|all]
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
from cm3d_pipeline.training.config import TrainingConfig  # noqa: E402
from cm3d_pipeline.training.dataset import TrainingDataset, collate  # noqa: E402
from cm3d_pipeline.training.decode import decode_detections  # noqa: E402
from cm3d_pipeline.training.losses import centerpoint_loss  # noqa: E402
from cm3d_pipeline.training.model import build_centerpoint, count_parameters  # noqa: E402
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


def bench_preset(name: str, root: Path, device: torch.device, repeats: int) -> dict:
    config = TrainingConfig.preset_config(name)
    data = build_training_set(root / "logs", root / "labels", "ground_truth_boxes", config, scenes=["bench"])
    ref = data.frames[-1]  # the last keyframe has the preset's full number of past sweeps
    dataset = TrainingDataset([ref] * config.optim.batch_size, data.targets, data.reader, config)
    points = data.reader.points(ref)
    load_s = _timed(lambda: dataset[(0, 1)], torch.device("cpu"), repeats)
    batch = collate([dataset[(i, 0)] for i in range(config.optim.batch_size)]).to(device)
    model = build_centerpoint(config, seed=0).to(device)
    opt = torch.optim.AdamW(model.parameters(), 1e-4, weight_decay=0.01)
    amp = device.type == "cuda" and config.optim.mixed_precision
    scaler = torch.amp.GradScaler("cuda", enabled=amp)

    def step() -> None:
        model.train()
        with torch.autocast("cuda", dtype=torch.float16) if amp else nullcontext():
            out = model(batch.points, batch.batch_index, batch.size)
        loss = centerpoint_loss(out, batch.targets, config.loss)["loss"]
        scaler.scale(loss).backward()
        scaler.unscale_(opt)
        torch.nn.utils.clip_grad_norm_(model.parameters(), config.optim.grad_clip_norm)
        scaler.step(opt)
        scaler.update()
        opt.zero_grad(set_to_none=True)

    step_s = _timed(step, device, repeats)
    one = torch.from_numpy(points).to(device)
    index = torch.zeros(len(points), dtype=torch.int64, device=device)

    model.eval()
    with torch.no_grad():
        forward_s = _timed(lambda: model(one, index, 1), device, repeats)
        out = model(one, index, 1)
        decode_s = _timed(lambda: decode_detections(out, config), device, repeats)
    pillarize_s = _timed(lambda: Pillarizer(config.grid).eval()(one, index, 1), device, repeats)
    return {
        "points_per_frame": int(len(points)), "sweeps": config.data.num_sweeps, "parameters": count_parameters(model),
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
    args = parser.parse_args()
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
            figures["devices"][dev] = {"name": name, "presets": {}}
            for preset in ("tiny", "nuscenes"):
                f = bench_preset(preset, root, device, args.repeats if device.type == "cuda" or preset == "tiny" else 2)
                figures["devices"][dev]["presets"][preset] = f
                print(f"{name:>24} {preset:>8}: train {f['train_frames_per_s']:6.2f} frames/s (batch {f['batch_size']}), "
                      f"inference {f['inference_ms_per_frame']:7.1f} ms/frame (forward {f['forward_ms_per_frame']:.1f}), loading {f['frame_loading_ms']:6.1f} ms/frame, "
                      f"{f['points_per_frame']} points")
    path = write_results("training", figures)
    print(f"written to {path}")


if __name__ == "__main__":
    main()
