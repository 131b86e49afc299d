"""Multi-process training under `torchrun`: the process group, count reduction, synced BatchNorm.

`torchrun` sets RANK, WORLD_SIZE and LOCAL_RANK; with WORLD_SIZE > 1 the trainer joins a
process group (NCCL on CUDA, gloo on the CPU), shards every global batch, normalises losses
by the global counts and averages gradients through DistributedDataParallel. BatchNorm then
uses statistics of the global batch: torch's SyncBatchNorm on CUDA, and on the CPU (where
SyncBatchNorm refuses to run) `AllReduceBatchNorm`, which all-reduces the moments with autograd,
so N processes compute what one process computes over the same frames.

`train_under_torchrun` is the one way training starts several processes (the model assets'
`nproc` and `cm3d train --nproc`): it writes the job to a folder and runs torchrun over the
worker module `cm3d_pipeline.training.torchrun_worker`.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import torch
import torch.distributed as dist
import torch.distributed.nn.functional as dist_fn
from torch import Tensor, nn
from torch.nn.modules.batchnorm import _BatchNorm

from cm3d_pipeline.atomic import atomic_write_json
from cm3d_pipeline.training.config import TrainingConfig
from cm3d_pipeline.training.errors import TrainingDataError
from cm3d_pipeline.training.frames import FrameRef
from cm3d_pipeline.training.split import frames_to_json

logger = logging.getLogger(__name__)

WORKER_MODULE = "cm3d_pipeline.training.torchrun_worker"
JOB_FILE = "job.json"


@dataclass(frozen=True)
class ProcessInfo:
    """This process's place in the run.

    Attributes:
        rank, world_size, local_rank: from torchrun's environment (0, 1, 0 when run alone).
        device: the device this process trains on.
    """

    rank: int
    world_size: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def process_info(device: str) -> ProcessInfo:
    """Read torchrun's environment and join the process group when there are several processes.

    Args:
        device: "cpu", "cuda" (each process takes cuda:LOCAL_RANK) or "cuda:N".

    Raises:
        TrainingDataError: CUDA was asked for and is not available.
    """
    rank = int(os.environ.get("RANK", "0"))
    world = int(os.environ.get("WORLD_SIZE", "1"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise TrainingDataError(f"--device {device}: CUDA is not available on this machine (torch {torch.__version__})")
        dev = torch.device(device if ":" in device else f"cuda:{local}")
        torch.cuda.set_device(dev)
    else:
        dev = torch.device(device)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo")
    return ProcessInfo(rank, world, local, dev)


def sum_over_processes(t: Tensor) -> Tensor:
    """The sum of `t` over all processes (no gradient); `t` itself when run alone."""
    if not (dist.is_available() and dist.is_initialized()):
        return t
    out = t.detach().clone()
    dist.all_reduce(out)
    return out


class AllReduceBatchNorm(_BatchNorm):
    """BatchNorm whose training statistics span every process (CPU-capable SyncBatchNorm).

    Same parameters and buffers as nn.BatchNorm1d/2d, so state dicts move between them.
    Input (N, C) or (N, C, H, W).
    """

    def _check_input_dim(self, input: Tensor) -> None:
        if input.dim() not in (2, 4):
            raise ValueError(f"AllReduceBatchNorm expects (N, C) or (N, C, H, W) input, got {tuple(input.shape)}")

    def forward(self, x: Tensor) -> Tensor:
        if not (self.training and dist.is_available() and dist.is_initialized()):
            return super().forward(x)
        dims = [0] if x.dim() == 2 else [0, 2, 3]
        shape = (1, -1) if x.dim() == 2 else (1, -1, 1, 1)
        local_n = x.new_tensor([x.numel() / x.shape[1]])
        moments = dist_fn.all_reduce(torch.cat([x.sum(dims), local_n]))
        n = moments[-1]
        mean = moments[:-1] / n
        var = dist_fn.all_reduce(((x - mean.view(shape)) ** 2).sum(dims)) / n
        if self.track_running_stats and self.running_mean is not None and self.running_var is not None:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                self.running_mean.mul_(1 - m).add_(mean.detach(), alpha=m)
                self.running_var.mul_(1 - m).add_(var.detach() * n / (n - 1).clamp(min=1), alpha=m)
        y = (x - mean.view(shape)) / torch.sqrt(var.view(shape) + self.eps)
        if self.affine:
            y = y * self.weight.view(shape) + self.bias.view(shape)
        return y


def sync_batchnorm(model: nn.Module, device: torch.device) -> nn.Module:
    """Replace every BatchNorm by its synchronised form (in place; parameters and buffers kept)."""
    if device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(model)
    for name, child in list(model.named_children()):
        if isinstance(child, _BatchNorm) and not isinstance(child, AllReduceBatchNorm):
            synced = AllReduceBatchNorm(child.num_features, child.eps, child.momentum, child.affine, child.track_running_stats)
            synced.load_state_dict(child.state_dict())
            setattr(model, name, synced)
        else:
            sync_batchnorm(child, device)
    return model


def write_job(config: TrainingConfig, frames: Sequence[FrameRef], *, log_dir: str | Path, label_root: str | Path,
              targets: str, run_dir: str | Path, init: str | Path | None, device: str, restart: bool = False) -> Path:
    """Write the job a torchrun worker reads (`<run_dir>/../.<name>.inputs/job.json`); returns its folder."""
    run_dir = Path(run_dir)
    job_dir = run_dir.parent / f".{run_dir.name}.inputs"
    atomic_write_json(job_dir / JOB_FILE, {
        "config": config.to_dict(), "frames": frames_to_json(frames), "log_dir": str(log_dir), "label_root": str(label_root),
        "targets": targets, "run_dir": str(run_dir), "init": str(init) if init is not None else None, "device": device,
        "restart": restart})
    return job_dir


def train_under_torchrun(
    config: TrainingConfig, frames: Sequence[FrameRef], *, log_dir: str | Path, label_root: str | Path, targets: str,
    run_dir: str | Path, init: str | Path | None, device: str, nproc: int, restart: bool = False,
    capture_output: bool = True,
) -> None:
    """Train `config` on exactly `frames` into `run_dir` with `nproc` torchrun processes (rank 0 writes).

    The job travels as `<run_dir>/../.<name>.inputs/job.json`, read by the worker module: no
    command line is parsed twice (torchrun's own parser would take options such as --logs).

    Args:
        capture_output: keep the workers' output (the model assets) or let it reach the terminal
            (`cm3d train --nproc`).

    Raises:
        TrainingDataError: torchrun or a worker failed; the message ends with the last lines it printed.
    """
    run_dir = Path(run_dir)
    job_dir = write_job(config, frames, log_dir=log_dir, label_root=label_root, targets=targets, run_dir=run_dir, init=init,
                        device=device, restart=restart)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
           "-m", WORKER_MODULE, str(job_dir)]
    logger.info("training %s under torchrun with %d processes into %s", targets, nproc, run_dir)
    done = subprocess.run(cmd, capture_output=capture_output, text=True)
    if done.returncode != 0:
        tail = ((done.stderr or done.stdout or "") if capture_output else "").strip().splitlines()[-5:]
        detail = f": {' | '.join(tail)}" if tail else " (the workers' output is above)"
        raise TrainingDataError(f"torchrun training of {targets} into {run_dir} failed (exit {done.returncode}){detail}")
