"""Training behaviour: one-batch overfit, checkpoints and initialisation, resume, DDP, run folders."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from cm3d_pipeline.training.checkpoint import initialise_from, read_checkpoint
from cm3d_pipeline.training.dataset import TrainingDataset, collate
from cm3d_pipeline.training.decode import decode_detections
from cm3d_pipeline.training.errors import CheckpointError
from cm3d_pipeline.training.losses import centerpoint_loss
from cm3d_pipeline.training.model import build_centerpoint
from cm3d_pipeline.training.trainer import train_detector
from cm3d_pipeline.training.training_set import build_training_set
from tests.training._data import tiny

REPO = Path(__file__).resolve().parents[2]
# a quarter of the tiny preset's area (64 x 64 head): fast enough for several runs per test
SMALL = {"grid.point_range_m": [-25.6, -25.6, -5.0, 25.6, 25.6, 3.0], "optim.batch_size": 2}
SMALL_ARGS = ["--set", "grid.point_range_m=[-25.6,-25.6,-5,25.6,25.6,3]", "--batch-size", "2"]


def _train_cmd(root: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "cm3d_pipeline.commands.cli", "train", "--logs", str(root / "logs"), "--labels",
            str(root / "labels"), "--targets", "ground_truth_boxes", "--preset", "tiny", "--out", str(out),
            *SMALL_ARGS, *extra]


def _train_here(root: Path, out: Path, *extra: str) -> None:
    """The same `cm3d train` command line, in this process (one thread, as the subprocesses): a reference run
    without another interpreter start."""
    from cm3d_pipeline.commands import cli

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the subprocesses' OMP_NUM_THREADS=1: the same float sums in the same order
    try:
        assert cli.main(_train_cmd(root, out, *extra)[3:]) == 0
    finally:
        torch.set_num_threads(threads)


def _env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")


def _signals_default() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


@pytest.mark.slow
def test_one_batch_overfit_recovers_the_boxes(train_root: Path) -> None:
    # momentum 1: evaluation-mode BatchNorm uses the statistics of the one batch it saw
    config = tiny(**SMALL, **{"model.batchnorm_momentum": 1.0})
    data = build_training_set(train_root / "logs", train_root / "labels", "ground_truth_boxes", config)
    sample = TrainingDataset(data.frames, data.targets, data.reader, config, augment=False)[0]
    batch = collate([sample])
    model = build_centerpoint(config, seed=0)
    opt = torch.optim.AdamW(model.parameters(), 3e-3, weight_decay=0.0)
    losses = []
    for _ in range(150):  # 80 left two small boxes 0.5-0.6 m off on one thread (the float order decides)
        model.train()
        terms = centerpoint_loss(model(batch.points, batch.batch_index, 1), batch.targets, config.loss)
        terms["loss"].backward()
        opt.step()
        opt.zero_grad()
        losses.append(float(terms["loss"].detach()))
    assert losses[-1] < 0.06 * losses[0]
    model.eval()
    with torch.no_grad():
        det = decode_detections(model(batch.points, batch.batch_index, 1), config)[0]
    gt, labels = sample.boxes.numpy(), sample.labels.numpy()
    found = [bool(((np.linalg.norm(det.boxes[:, :2] - b[:2], axis=1) < 0.5) & (det.labels == c)).any()) for b, c in zip(gt, labels)]
    assert len(gt) >= 10 and np.mean(found) >= 0.9


class _RunsCode:
    """A pickle payload that would create a file when unpickled without weights_only."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_a_checkpoint_that_carries_code_is_refused_without_running_it(tmp_path: Path) -> None:
    marker = tmp_path / "code_ran"
    hostile = tmp_path / "checkpoint.pt"
    torch.save({"format": "cm3d.detector", "model": {}, "payload": _RunsCode(marker)}, hostile)
    with pytest.raises(CheckpointError, match=r"checkpoint\.pt.*cannot be read"):
        read_checkpoint(hostile)
    assert not marker.exists()


def test_checkpoint_loads_weights_only_and_initialises_another_head(train_root: Path, tmp_path: Path) -> None:
    config = tiny(**SMALL, **{"optim.epochs": 1})
    data = build_training_set(train_root / "logs", train_root / "labels", "ground_truth_boxes", config)
    result = train_detector(config, data, tmp_path / "run")
    doc = read_checkpoint(result.checkpoint)  # torch.load(weights_only=True) inside
    assert doc["epoch"] == 1 and set(doc) >= {"model", "optimizer", "scheduler", "config", "history"}
    summary = json.loads(result.summary.read_text())
    assert summary["finished"] and summary["frames"] == {"synth-0000": [0, 1, 2], "synth-0001": [0, 1, 2]}
    assert summary["epochs"][0]["loss"] > 0 and summary["checkpoint_sha256"]

    # another class set: vehicles split differently, cones dropped
    groups = [["car"], ["truck"], ["construction_vehicle", "bus"], ["barrier"], ["motorcycle", "bicycle"], ["pedestrian"]]
    other = tiny(**SMALL, **{"data.task_groups": groups})
    model = build_centerpoint(other, seed=1)
    report = initialise_from(model, result.checkpoint, other)
    layers = {n.rsplit(".", 1)[0] for n in report.reinitialised}
    # the tasks without a same-class task in the checkpoint are re-initialised, by name
    assert "head.tasks.1.heatmap.0" in layers and "head.tasks.2.branches.offset.0" in layers
    assert "head.tasks.5.heatmap.0" in layers and not any(n.startswith(("backbone", "encoder", "neck")) for n in layers)
    assert report.task_map == [0, None, None, 3, 4, None]
    assert torch.equal(model.state_dict()["backbone.blocks.0.0.weight"], doc["model"]["backbone.blocks.0.0.weight"])
    assert torch.equal(model.state_dict()["head.tasks.4.heatmap.0.weight"], doc["model"]["head.tasks.4.heatmap.0.weight"])

    with pytest.raises(CheckpointError, match=r"preset 'tiny'.*grid\.pillar_size_m \(\[0\.4, 0\.4\] in the checkpoint"):
        nusc = tiny().with_overrides(**{"grid.pillar_size_m": [0.2, 0.2], "preset": "nuscenes"})
        initialise_from(build_centerpoint(nusc, seed=0), result.checkpoint, nusc)
    broken = tmp_path / "broken.pt"
    broken.write_bytes(result.checkpoint.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match=r"broken\.pt: cannot be read"):
        read_checkpoint(broken)


def test_run_folder_of_another_run_is_refused(train_root: Path, tmp_path: Path) -> None:
    config = tiny(**SMALL, **{"optim.epochs": 1})
    data = build_training_set(train_root / "logs", train_root / "labels", "ground_truth_boxes", config)
    train_detector(config, data, tmp_path / "run")
    again = train_detector(config, data, tmp_path / "run")  # finished run: nothing to do
    assert again.resumed_from_epoch == 1 and len(again.history) == 1
    with pytest.raises(CheckpointError, match=r"holds another run \(its config differs\).*--restart"):
        train_detector(config.with_overrides(**{"optim.lr_max": 1e-4}), data, tmp_path / "run")


@pytest.mark.slow
def test_resume_after_a_crash_equals_an_uninterrupted_run(train_root: Path, tmp_path: Path) -> None:
    extra = ["--epochs", "4"]
    _train_here(train_root, tmp_path / "whole", *extra)
    crashed = tmp_path / "crashed"
    proc = subprocess.Popen(_train_cmd(train_root, crashed, *extra), env=_env(), preexec_fn=_signals_default,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    summary = crashed / "train.json"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if summary.exists() and json.loads(summary.read_text())["epochs_done"] >= 1:
            break
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)  # a crash: no cleanup, no final summary
    proc.wait()
    done = json.loads(summary.read_text())["epochs_done"]
    assert 1 <= done < 4, "the run must be killed mid-way for this test to mean anything"
    _train_here(train_root, crashed, *extra)  # the same command resumes it (in this process, as the reference run)
    resumed = json.loads(summary.read_text())
    assert resumed["resumed_at"] == [done] and resumed["finished"]
    a = read_checkpoint(tmp_path / "whole" / "checkpoint.pt")["model"]
    b = read_checkpoint(crashed / "checkpoint.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not list(crashed.glob(".*.partial"))


@pytest.mark.slow
def test_two_gloo_processes_follow_the_single_process_loss_curve(train_root: Path, tmp_path: Path) -> None:
    extra = ["--epochs", "2", "--lr", "3e-4", "--copy-paste", "off"]
    _train_here(train_root, tmp_path / "one", *extra)
    _train_here(train_root, tmp_path / "two", *extra, "--nproc", "2")  # this process launches torchrun, as `cm3d train` does
    one_run = json.loads((tmp_path / "one" / "train.json").read_text())
    two_run = json.loads((tmp_path / "two" / "train.json").read_text())
    assert two_run["world_size"] == 2 and one_run["world_size"] == 1
    curve_one = [x for e in one_run["epochs"] for x in e["step_loss"]]
    curve_two = [x for e in two_run["epochs"] for x in e["step_loss"]]
    assert len(curve_one) == len(curve_two) == 6
    assert curve_two[0] == pytest.approx(curve_one[0], rel=1e-6)  # same weights, same frames, same normalisation
    assert curve_two == pytest.approx(curve_one, rel=2e-3)  # float sums in another order drift only slowly


@pytest.mark.slow
def test_train_model_under_torchrun_publishes_the_checkpoint(train_root: Path, tmp_path: Path) -> None:
    """The model stages' nproc > 1 path: cm3d train under torchrun (2 gloo processes), then the record."""
    from cm3d_pipeline.training.frames import FrameRef
    from cm3d_pipeline.training.runs import train_model

    config = tiny(**SMALL, **{"optim.epochs": 1})
    frames = [FrameRef("synth-0000", i) for i in range(3)] + [FrameRef("synth-0001", 0)]
    record = train_model(config, log_dir=train_root / "logs", label_root=train_root / "labels", targets="ground_truth_boxes",
                         frames=frames, run_dir=tmp_path / "run", artifact_dir=tmp_path / "ckpts", nproc=2)
    assert record["world_size"] == 2 and record["num_frames"] == 4
    assert record["frames"] == {"synth-0000": [0, 1, 2], "synth-0001": [0]}
    assert Path(record["checkpoint"]) == tmp_path / "ckpts" / f"{record['sha256']}.pt"
    assert read_checkpoint(record["checkpoint"])["epoch"] == 1


def test_the_torchrun_worker_trains_the_job_it_is_given(train_root: Path, tmp_path: Path, capsys) -> None:
    """What each torchrun process runs, here alone in this process: the job file's config on its frames."""
    from cm3d_pipeline.training import torchrun_worker
    from cm3d_pipeline.training.distributed import write_job
    from cm3d_pipeline.training.frames import FrameRef

    config = tiny(**SMALL, **{"optim.epochs": 1})
    frames = [FrameRef("synth-0000", 0), FrameRef("synth-0001", 0)]
    job = write_job(config, frames, log_dir=train_root / "logs", label_root=train_root / "labels", targets="ground_truth_boxes",
                    run_dir=tmp_path / "run", init=None, device="cpu")
    assert torchrun_worker.main([str(job)]) == 0
    summary = json.loads((tmp_path / "run" / "train.json").read_text())
    assert summary["frames"] == {"synth-0000": [0], "synth-0001": [0]} and summary["epochs_done"] == 1
    bad = write_job(config, frames, log_dir=train_root / "logs", label_root=train_root / "labels", targets="no_such_asset",
                    run_dir=tmp_path / "bad", init=None, device="cpu")
    assert torchrun_worker.main([str(bad)]) == 2 and "no_such_asset" in capsys.readouterr().err
    assert torchrun_worker.main([]) == 2
