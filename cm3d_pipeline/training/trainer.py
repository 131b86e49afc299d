"""The training loop: AdamW + one-cycle, gradient clipping, per-epoch atomic checkpoints, resume, DDP.

Determinism: weights come from `build_centerpoint(config, seed)`, the data order of epoch e
from a generator seeded by (seed, e), a frame's augmentation from (seed, e, frame), so a run
resumed from its last checkpoint reaches the same final weights as an uninterrupted one (CPU),
and N processes under torchrun follow the loss curve of one process with the same global batch.

`train_detector` writes `<out>/checkpoint.pt` (after every epoch) and `<out>/train.json`
(config, frames, targets, loss terms per epoch, seconds), both atomically.

The model is a kind (`camera_config.ModelKind`): CenterPoint (LiDAR), BEVFusion (camera + LiDAR) or
BEVFusion-C (camera only); the camera models take a `CameraConfig` and read each frame's
images through `camera_data.CameraData`. The kind and the camera config are part of the run's
identity (checkpoint `model_kind` / `camera_config`, train.json `model` / `camera_config`).
Camera models train without copy-paste (pasted LiDAR objects have no pixels: the combination
is refused) and in one process.
"""

from __future__ import annotations

import logging
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from cm3d_pipeline.atomic import atomic_write_json, remove_stale_partials
from cm3d_pipeline.training.camera_config import CAMERA_MODELS, CameraConfig
from cm3d_pipeline.training.camera_data import CameraData
from cm3d_pipeline.training.checkpoint import (
    InitReport, checkpoint_camera_config, checkpoint_config, checkpoint_model_kind, file_sha256, initialise_from,
    read_checkpoint, save_checkpoint,
)
from cm3d_pipeline.training.config import TrainingConfig, TrainingConfigError
from cm3d_pipeline.training.copy_paste import ObjectDatabase
from cm3d_pipeline.training.dataset import EpochBatchSampler, TrainingDataset, collate
from cm3d_pipeline.training.distributed import ProcessInfo, process_info, sum_over_processes, sync_batchnorm
from cm3d_pipeline.training.errors import CheckpointError, TrainingDataError
from cm3d_pipeline.training.frames import FrameRef
from cm3d_pipeline.training.image_backbone import load_image_backbone_weights
from cm3d_pipeline.training.fusion import build_model, check_model_kind, forward_model
from cm3d_pipeline.training.losses import LOSS_TERMS, centerpoint_loss, depth_loss
from cm3d_pipeline.training.model import count_parameters
from cm3d_pipeline.training.training_set import TrainingSet
from cm3d_pipeline.training.view_transform import depth_bin_targets

logger = logging.getLogger(__name__)

CHECKPOINT_NAME = "checkpoint.pt"
SUMMARY_NAME = "train.json"
_PROGRESS_EVERY_S = 30.0


@dataclass
class TrainResult:
    """A finished run: where its files are and what it measured."""

    checkpoint: Path
    summary: Path
    history: list[dict[str, Any]]
    seconds: float
    resumed_from_epoch: int = 0


def train_detector(config: TrainingConfig, data: TrainingSet, out_dir: str | Path, *, init: str | Path | None = None,
                   device: str = "cpu", restart: bool = False, replace_other_run: bool = False,
                   model: str = "centerpoint", camera: CameraConfig | None = None) -> TrainResult:
    """Train a detector on `data`, resuming from `<out_dir>/checkpoint.pt` when it holds this run.

    Args:
        config: the full training config (preset plus overrides).
        data: frames, targets and reader.
        out_dir: run folder; checkpoint.pt and train.json go there.
        init: initialise from this checkpoint (backbone always; head tasks with the same
            classes); ignored when resuming.
        device: "cpu" or "cuda" ("cuda" under torchrun takes the process's local GPU).
        restart: start over even if out_dir holds a checkpoint of this or another run.
        replace_other_run: start over when out_dir holds another run (other config, frames,
            targets, init, model kind or camera config), but resume this run's checkpoint (what
            a re-materialized asset wants).
        model: "centerpoint", "bevfusion" or "bevfusion-c".
        camera: the camera preset of a camera model (required for those; None for CenterPoint).

    Raises:
        TrainingDataError: no frames, or a camera model asked to run in several processes;
        TrainingConfigError: an unknown model kind, a missing or superfluous camera config, or
            copy-paste with a camera model; CheckpointError: a checkpoint that does not fit.
    """
    if not data.frames:
        raise TrainingDataError("no training frames (the chosen scenes have no keyframes with targets)")
    check_camera_training(config, model, camera)
    proc = process_info(device)
    if proc.distributed and model in CAMERA_MODELS:
        raise TrainingDataError(f"a {model} model trains in one process (its camera branch skips frames without cameras, "
                                "which multi-process BatchNorm cannot follow); run without --nproc")
    cameras = CameraData(data.reader, camera, cache=config.data.cache_frames) if camera is not None else None
    if cameras is not None:
        cameras.require_cameras([ref.scene for ref in data.frames], model)
    out = Path(out_dir)
    ckpt_path = out / CHECKPOINT_NAME
    if proc.is_main and out.is_dir():
        remove_stale_partials(ckpt_path)  # left by a killed run's interrupted write
    frames_json = _frames_json(data.frames)
    digest = data.digest()
    resume = None if restart else existing_run(out, config, data, init, replace=replace_other_run, model=model, camera=camera)
    batch = _effective_batch(config.optim.batch_size, len(data.frames), proc.world_size)

    detector = build_model(model, config, camera, seed=config.optim.seed)
    backbone_weights = resume.get("image_backbone_weights") if resume is not None else None
    if resume is None and camera is not None and camera.backbone_weights:
        backbone_weights = _load_backbone_weights(detector, camera.backbone_weights)
    init_report: InitReport | None = None
    if resume is None and init is not None:
        init_report = initialise_from(detector, init, config)
    detector.to(proc.device)
    if proc.distributed and config.optim.sync_batchnorm:
        sync_batchnorm(detector, proc.device)
    net: nn.Module = detector
    if proc.distributed:
        ids = [proc.device.index] if proc.device.type == "cuda" else None
        net = nn.parallel.DistributedDataParallel(detector, device_ids=ids)

    steps_per_epoch = len(data.frames) // batch
    epochs = config.epochs_for(steps_per_epoch)
    optimizer, scheduler = _optimiser(detector, config, steps_per_epoch * epochs)
    amp = config.optim.mixed_precision and proc.device.type == "cuda"
    scaler = torch.amp.GradScaler("cuda", enabled=amp)
    start_epoch, history = 0, []
    if resume is not None:
        detector.load_state_dict(resume["model"])
        optimizer.load_state_dict(resume["optimizer"])
        scheduler.load_state_dict(resume["scheduler"])
        if resume.get("scaler"):
            scaler.load_state_dict(resume["scaler"])
        start_epoch, history = int(resume["epoch"]), list(resume.get("history", []))
        init_report_dict = resume.get("init")
        resumes = list(resume.get("resumed_at", [])) + ([start_epoch] if start_epoch < epochs else [])
        if proc.is_main:
            logger.info("resuming %s at epoch %d of %d", ckpt_path, start_epoch + 1, epochs)
    else:
        init_report_dict = init_report.to_dict() if init_report else None
        resumes = []

    database = _database(config, data) if config.augment.copy_paste else None
    dataset = TrainingDataset(data.frames, data.targets, data.reader, config, database, camera=cameras)
    camera_dict = camera.to_dict() if camera is not None else None
    summary = {
        "format": "cm3d-train-run", "preset": config.preset, "model": model, "camera_config": camera_dict,
        "config": config.to_dict(),
        "classes": list(config.classes), "parameters": count_parameters(detector), "device": str(proc.device),
        "world_size": proc.world_size, "batch_size": batch, "steps_per_epoch": steps_per_epoch, "epochs_planned": epochs,
        "targets": data.description, "targets_sha256": digest, "num_frames": len(data.frames), "frames": frames_json,
        "init": init_report_dict, "copy_paste_objects": len(database) if database is not None else None,
        "resumed_at": resumes, "image_backbone_weights": backbone_weights,
    }
    if proc.is_main:
        logger.info("training %s %s%s on %d frames (%s), %d parameters, %d epochs of %d steps (batch %d), %s, %d process(es)",
                    model, config.preset, f" (camera preset {camera.preset})" if camera is not None else "", len(data.frames),
                    data.description.get("asset", "targets"), summary["parameters"],
                    epochs, steps_per_epoch, batch, proc.device, proc.world_size)
    started = time.perf_counter()
    previous_seconds = float(sum(h.get("seconds", 0.0) for h in history))
    empty: set[FrameRef] = set()
    for epoch in range(start_epoch, epochs):
        record = _run_epoch(net, detector, model, dataset, optimizer, scheduler, scaler, config, proc, epoch, batch, amp, empty)
        history.append(record)
        if proc.is_main:
            logger.info("epoch %d/%d  loss %.4f (heatmap %.4f, offset %.4f, z %.4f, size %.4f, rotation %.4f, "
                        "velocity %.4f)  lr %.2e  %.1f frames/s  %.1f s", epoch + 1, epochs, record["loss"],
                        record["heatmap"], record["offset"], record["z"], record["size"], record["rotation"],
                        record["velocity"], record["lr"], record["frames_per_s"], record["seconds"])
            save_checkpoint(ckpt_path, {
                "config": config.to_dict(), "model_kind": model, "camera_config": camera_dict,
                "epoch": epoch + 1, "model": detector.state_dict(),
                "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                "scaler": scaler.state_dict() if amp else None, "history": history, "frames": frames_json,
                "targets_sha256": digest, "init": init_report_dict, "resumed_at": resumes,
                "image_backbone_weights": backbone_weights,
            })
            _write_summary(out, summary, history, previous_seconds + time.perf_counter() - started, empty, ckpt_path)
    if proc.distributed:
        torch.distributed.barrier()
    seconds = previous_seconds + time.perf_counter() - started
    if proc.is_main:
        _write_summary(out, summary, history, seconds, empty, ckpt_path, final=True)
    return TrainResult(ckpt_path, out / SUMMARY_NAME, history, seconds, start_epoch)


def _load_backbone_weights(detector: nn.Module, path: str) -> dict[str, str]:
    """Fill a camera model's image backbone from `camera.backbone_weights`; what train.json records of the file."""
    load_image_backbone_weights(detector.camera.backbone, path)
    logger.info("image backbone initialised from %s", path)
    return {"path": str(Path(path).resolve()), "sha256": file_sha256(path)}


def _run_epoch(net: nn.Module, model: nn.Module, kind: str, dataset: TrainingDataset, optimizer: torch.optim.Optimizer,
               scheduler: Any, scaler: torch.amp.GradScaler, config: TrainingConfig, proc: ProcessInfo, epoch: int,
               batch: int, amp: bool, empty: set[FrameRef]) -> dict[str, Any]:
    sampler = EpochBatchSampler(len(dataset), batch, seed=config.optim.seed, epoch=epoch, rank=proc.rank,
                                world_size=proc.world_size)
    loader = torch.utils.data.DataLoader(dataset, batch_sampler=sampler, collate_fn=collate,
                                         num_workers=config.optim.num_workers)
    net.train()
    reducer = sum_over_processes if proc.distributed else None
    sums = torch.zeros(len(LOSS_TERMS), dtype=torch.float64)
    step_losses: list[float] = []
    start = last_report = time.perf_counter()
    steps = 0
    for steps, frames in enumerate(loader, start=1):
        empty.update(frames.empty_refs())
        frames = frames.to(proc.device)
        autocast = torch.autocast("cuda", dtype=torch.float16) if amp else nullcontext()
        with autocast:
            output = forward_model(net, kind, frames.points, frames.batch_index, frames.size, frames.camera)
        terms = centerpoint_loss(output, frames.targets, config.loss, count_reducer=reducer)
        if output.depth_logits is not None:
            _add_depth_term(terms, output.depth_logits, frames, model)
        # DDP averages gradients over processes; the loss is already normalised by global counts
        scaler.scale(terms["loss"] * proc.world_size).backward()
        scaler.unscale_(optimizer)
        torch.nn.utils.clip_grad_norm_(model.parameters(), config.optim.grad_clip_norm)
        scaler.step(optimizer)
        scaler.update()
        optimizer.zero_grad(set_to_none=True)
        scheduler.step()
        step = torch.stack([terms[name].detach().double().cpu() for name in LOSS_TERMS])
        sums += step
        step_losses.append(float(sum_over_processes(step[:1])))
        if proc.is_main and time.perf_counter() - last_report > _PROGRESS_EVERY_S:
            last_report = time.perf_counter()
            logger.info("  epoch %d: step %d/%d, loss %.4f", epoch + 1, steps, len(sampler), float(sums[0]) / steps)
    sums = sum_over_processes(sums)
    seconds = time.perf_counter() - start
    means = (sums / max(steps, 1)).tolist()
    record: dict[str, Any] = {"epoch": epoch + 1, **dict(zip(LOSS_TERMS, means))}
    record.update({"lr": float(scheduler.get_last_lr()[0]), "steps": steps, "seconds": seconds,
                   "frames_per_s": steps * batch / seconds if seconds > 0 else 0.0, "step_loss": step_losses})
    return record


def _add_depth_term(terms: dict[str, Tensor], depth_logits: Tensor, frames: Any, model: nn.Module) -> None:
    """A camera model's LiDAR depth supervision (`camera.depth_loss_weight`): term "depth", added to the loss in place.

    Camera models train in one process, so the term needs no reduction over processes.
    """
    cam = frames.camera
    bins = depth_bin_targets(frames.points, frames.batch_index, cam.intrinsics, cam.T_lidar_from_camera, cam.bev_aug,
                             cam.camera_mask, cam.image_size, tuple(depth_logits.shape[-2:]),
                             model.camera.view_transform.depths_m)
    terms["depth"] = depth_loss(depth_logits, bins)
    terms["loss"] = terms["loss"] + model.camera_config.depth_loss_weight * terms["depth"]


def _optimiser(model: nn.Module, config: TrainingConfig, total_steps: int) -> tuple[torch.optim.Optimizer, Any]:
    o = config.optim
    optimizer = torch.optim.AdamW(model.parameters(), lr=o.lr_max / o.div_factor, betas=(o.momentum_range[0], 0.999),
                                  weight_decay=o.weight_decay)
    scheduler = torch.optim.lr_scheduler.OneCycleLR(
        optimizer, max_lr=o.lr_max, total_steps=max(1, total_steps), pct_start=o.pct_start,
        div_factor=o.div_factor, base_momentum=min(o.momentum_range), max_momentum=max(o.momentum_range),
        cycle_momentum=True, anneal_strategy="cos")
    return optimizer, scheduler


def _effective_batch(batch: int, num_frames: int, world: int) -> int:
    """The global batch, shrunk (to a multiple of the process count) when there are fewer frames."""
    if batch % world:
        raise TrainingDataError(f"batch size {batch} is not divisible by the {world} training processes")
    if num_frames >= batch:
        return batch
    shrunk = (num_frames // world) * world
    if shrunk == 0:
        raise TrainingDataError(f"{num_frames} training frames cannot feed {world} processes (at least one frame each)")
    logger.warning("only %d training frames: global batch reduced from %d to %d", num_frames, batch, shrunk)
    return shrunk


def _database(config: TrainingConfig, data: TrainingSet) -> ObjectDatabase:
    logger.info("building the copy-paste object database from %d frames", len(data.frames))
    started = time.perf_counter()
    db = ObjectDatabase.build(data.frames, data.targets, data.reader.points, config.augment.copy_paste_min_points)
    counts = {config.classes[k]: v for k, v in db.counts().items()}
    logger.info("copy-paste database: %d objects (%s) in %.1f s", len(db), ", ".join(f"{k} {v}" for k, v in counts.items()),
                time.perf_counter() - started)
    return db


def _frames_json(frames: list[FrameRef]) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for ref in frames:
        out.setdefault(ref.scene, []).append(ref.frame)
    return out


def check_camera_training(config: TrainingConfig, model: str, camera: CameraConfig | None) -> None:
    """Raise TrainingConfigError for a model kind / camera config / augmentation combination that cannot train.

    A camera model with copy-paste is refused rather than silently changed: pasted LiDAR
    objects have no pixels, so the image would contradict the points (`cm3d train`'s
    `--copy-paste auto` resolves to off for camera models).
    """
    check_model_kind(model, camera)
    if model in CAMERA_MODELS and config.augment.copy_paste:
        raise TrainingConfigError("augment.copy_paste (--copy-paste)", True,
                                  f"a {model} model cannot train with copy-paste: pasted LiDAR objects have no pixels")


def existing_run(out_dir: str | Path, config: TrainingConfig, data: TrainingSet, init: str | Path | None = None, *,
                 replace: bool = False, model: str = "centerpoint", camera: CameraConfig | None = None) -> dict[str, Any] | None:
    """The checkpoint in `out_dir` when it belongs to this run (same config, frames, targets, init, model kind
    and camera config), else None.

    Raises:
        CheckpointError: the folder holds another run and `replace` is False.
    """
    path = Path(out_dir) / CHECKPOINT_NAME
    if not path.exists():
        return None
    doc = read_checkpoint(path)
    stored = checkpoint_config(doc, path)
    stored_kind = checkpoint_model_kind(doc, path)
    init_sha = file_sha256(init) if init is not None else None
    stored_init = (doc.get("init") or {}).get("sha256")
    what = (f"it holds a {stored_kind} model, not a {model}" if stored_kind != model else
            "its camera config differs" if checkpoint_camera_config(doc, path) != camera else
            "its config differs" if stored != config else
            "it was trained on other frames" if doc.get("frames") != _frames_json(data.frames) else
            "its targets differ" if doc.get("targets_sha256") != data.digest() else
            "it was initialised from another checkpoint" if stored_init != init_sha else None)
    if what is None:
        return doc
    if replace:
        logger.info("%s holds another run (%s); training anew", path, what)
        return None
    raise CheckpointError(path, f"the run folder holds another run ({what}); choose another --out or pass --restart")


def _write_summary(out: Path, summary: dict[str, Any], history: list[dict[str, Any]], seconds: float,
                   empty: set[FrameRef], ckpt: Path, final: bool = False) -> None:
    doc = dict(summary)
    doc.update({"epochs": history, "epochs_done": len(history), "finished": final and len(history) == summary["epochs_planned"],
                "seconds": seconds, "frames_without_points": sorted(str(r) for r in empty), "checkpoint": ckpt.name})
    if final:
        doc["checkpoint_sha256"] = file_sha256(ckpt)
    atomic_write_json(out / SUMMARY_NAME, doc)
