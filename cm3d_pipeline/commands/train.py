"""`cm3d train` and `cm3d predict`: the detector from the command line (docs/training.md).

`cm3d train` learns a per-frame box asset of the label store (pseudo-labels or ground truth) on
the logs' LiDAR (and, with `--model bevfusion` or `bevfusion-c`, their camera images) and writes
RUN_DIR/checkpoint.pt and RUN_DIR/train.json; `--nproc N` runs it under torchrun with N
processes (training.distributed.train_under_torchrun; CenterPoint only). `cm3d predict` runs a
checkpoint of any model kind (the checkpoint says which) over every keyframe of the chosen
scenes and writes nuScenes results JSON with the sample tokens `cm3d export` uses.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path
from typing import Any, TextIO

from cm3d_pipeline.commands.overrides import add_set_argument, parse_overrides

logger = logging.getLogger(__name__)


def _scenes(text: str | None) -> list[str] | None:
    return [s.strip() for s in text.split(",") if s.strip()] if text else None


# -- cm3d train ---------------------------------------------------------------------------------
def add_train_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the `cm3d train` options."""
    from cm3d_pipeline.training.camera_config import MODEL_KINDS, camera_preset_names
    from cm3d_pipeline.training.config import preset_names

    parser.add_argument("--logs", required=True, metavar="LOG_DIR", help="folder or URL (s3://bucket/logs) of <scene>.mcap sensor logs")
    parser.add_argument("--labels", required=True, metavar="LABEL_ROOT", help="the label store holding the targets")
    parser.add_argument("--targets", required=True, metavar="ASSET",
                        help="per-frame box asset to learn, e.g. fused_pseudo_labels or ground_truth_boxes")
    parser.add_argument("--out", required=True, metavar="RUN_DIR", help="run folder: checkpoint.pt and train.json")
    parser.add_argument("--scenes", metavar="A,B", help="comma-separated scenes (default: every scene the asset has)")
    parser.add_argument("--frames", metavar="FRAMES.json",
                        help='train on exactly these keyframes: {"scene": [keyframe indices, ...]} (a train.json\'s "frames")')
    parser.add_argument("--preset", default="nuscenes", choices=preset_names(),
                        help="model and schedule preset (default nuscenes; tiny learns the synthetic world on a CPU)")
    parser.add_argument("--model", default="centerpoint", choices=MODEL_KINDS,
                        help="centerpoint (LiDAR, default), bevfusion (camera + LiDAR) or bevfusion-c (camera only)")
    parser.add_argument("--camera-preset", choices=camera_preset_names(),
                        help="camera branch preset of bevfusion / bevfusion-c (default: tiny with --preset tiny, else "
                             "nuscenes); --set camera.FIELD=JSON overrides one of its fields")
    parser.add_argument("--image-backbone-weights", metavar="STATE_DICT.pt",
                        help="bevfusion / bevfusion-c: start the image backbone from this local state_dict file "
                             "(camera.backbone_weights; default: random initialisation)")
    parser.add_argument("--config", metavar="CONFIG.json",
                        help="start from this full training config (a TrainingConfig dict, or a train.json) instead of --preset")
    parser.add_argument("--epochs", type=int, help="epochs (default: the preset's)")
    parser.add_argument("--batch-size", type=int, help="frames per step over all processes (default: the preset's)")
    parser.add_argument("--lr", type=float, help="one-cycle maximum learning rate (default: the preset's)")
    parser.add_argument("--seed", type=int, help="seed of initialisation, data order and augmentation (default 0)")
    parser.add_argument("--workers", type=int, help="DataLoader worker processes (default: the preset's)")
    parser.add_argument("--points", choices=("log", "lidar_sweeps"),
                        help="read points from the logs (the preset's sweeps, default) or the stored lidar_sweeps asset")
    parser.add_argument("--copy-paste", choices=("auto", "on", "off"), default="auto",
                        help="copy-paste augmentation; auto (default) is on when every target box is ground truth "
                             "and the model is centerpoint (camera models cannot take pasted LiDAR objects)")
    add_set_argument(parser, "augment.rotate_rad=0")
    parser.add_argument("--init", metavar="CKPT", help="initialise from this checkpoint (e.g. a pre-trained detector)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    parser.add_argument("--nproc", type=int, default=1, help="processes (GPUs) to train with, via torchrun (default 1)")
    parser.add_argument("--restart", action="store_true", help="start over even if RUN_DIR holds a checkpoint")


_CAMERA_PREFIX = "camera."


def training_config(args: argparse.Namespace) -> Any:
    """The TrainingConfig the `cm3d train` arguments describe (copy-paste still 'auto')."""
    from cm3d_pipeline.training.config import TrainingConfig

    config = _config_file(args.config) if args.config else TrainingConfig.preset_config(args.preset)
    overrides: dict[str, Any] = {
        "optim.epochs": args.epochs, "optim.batch_size": args.batch_size, "optim.lr_max": args.lr,
        "optim.seed": args.seed, "optim.num_workers": args.workers, "data.points_source": args.points,
    }
    overrides.update({k: v for k, v in parse_overrides(args.overrides).items() if not k.startswith(_CAMERA_PREFIX)})
    if args.copy_paste != "auto":
        overrides["augment.copy_paste"] = args.copy_paste == "on"
    return config.with_overrides(**{k: v for k, v in overrides.items() if v is not None})  # None: the option was not given


def camera_config(args: argparse.Namespace, config: Any) -> Any:
    """The CameraConfig of a camera model (`--camera-preset`, default tiny for the tiny preset, else
    nuscenes, plus `--set camera.FIELD=JSON` and `--image-backbone-weights`); None for CenterPoint.

    Raises:
        TrainingConfigError: an option that does not fit the model (naming it), or a bad camera field;
        CheckpointError: image backbone weights that are missing or do not fit (naming the file).
    """
    from cm3d_pipeline.training.camera_config import CAMERA_MODELS, default_camera_preset, load_camera_preset
    from cm3d_pipeline.training.config import TrainingConfigError
    from cm3d_pipeline.training.fusion import check_image_backbone_weights

    camera_sets = {k[len(_CAMERA_PREFIX):]: v for k, v in parse_overrides(args.overrides).items() if k.startswith(_CAMERA_PREFIX)}
    if args.image_backbone_weights is not None:
        camera_sets["backbone_weights"] = args.image_backbone_weights
    if args.model not in CAMERA_MODELS:
        for option, value in (("--camera-preset", args.camera_preset), ("--image-backbone-weights", args.image_backbone_weights)):
            if value is not None:
                raise TrainingConfigError(option, value,
                                          f"only camera models read images (--model {' or '.join(CAMERA_MODELS)}), not {args.model}")
        if camera_sets:
            raise TrainingConfigError(f"--set {_CAMERA_PREFIX}{next(iter(camera_sets))}", next(iter(camera_sets.values())),
                                      f"camera fields are for camera models (--model {' or '.join(CAMERA_MODELS)}), not {args.model}")
        return None
    if args.copy_paste == "on":
        raise TrainingConfigError("--copy-paste", "on", f"a {args.model} model cannot train with copy-paste: pasted LiDAR "
                                                        "objects have no pixels (use auto or off)")
    if args.nproc > 1:
        raise TrainingConfigError("--nproc", args.nproc, f"a {args.model} model trains in one process")
    name = args.camera_preset or default_camera_preset(config.preset)
    camera = load_camera_preset(name).with_overrides(**camera_sets)
    check_image_backbone_weights(camera)  # before any data is read
    return camera


def run_train(args: argparse.Namespace) -> int:
    """Train in this process, or with --nproc > 1 under torchrun (training.distributed); returns the exit code."""
    from cm3d_pipeline.training.distributed import train_under_torchrun
    from cm3d_pipeline.training.trainer import CHECKPOINT_NAME, SUMMARY_NAME, train_detector
    from cm3d_pipeline.training.training_set import build_training_set

    rank = int(os.environ.get("RANK", "0"))
    if rank > 0:
        logging.getLogger().setLevel(logging.WARNING)
    config = training_config(args)
    camera = camera_config(args, config)  # bad option combinations fail here, before reading any data
    frames = _frames_file(args.frames) if args.frames else None
    data = build_training_set(args.logs, args.labels, args.targets, config, scenes=_scenes(args.scenes), frames=frames)
    auto = data.stats.ground_truth_only and camera is None
    if args.copy_paste == "auto" and config.augment.copy_paste != auto:
        config = config.with_overrides(**{"augment.copy_paste": auto})
    if args.copy_paste == "auto" and camera is not None:
        why = f"a {args.model} model: pasted LiDAR objects have no pixels"
    elif args.copy_paste == "auto":
        why = "every target box is ground truth" if auto else "not every target box is ground truth"
    else:
        why = f"--copy-paste {args.copy_paste}"
    logger.info("copy-paste augmentation %s (%s)", "on" if config.augment.copy_paste else "off", why)
    out = Path(args.out)
    if args.nproc > 1 and "WORLD_SIZE" not in os.environ:
        train_under_torchrun(config, data.frames, log_dir=args.logs, label_root=args.labels, targets=args.targets, run_dir=out,
                             init=args.init, device=args.device, nproc=args.nproc, restart=args.restart, capture_output=False)
        summary = json.loads((out / SUMMARY_NAME).read_text())
        epochs, seconds = summary["epochs"], float(summary["seconds"])
        checkpoint, summary_path = out / CHECKPOINT_NAME, out / SUMMARY_NAME
    else:
        result = train_detector(config, data, out, init=args.init, device=args.device, restart=args.restart,
                                model=args.model, camera=camera)
        epochs, seconds, checkpoint, summary_path = result.history, result.seconds, result.checkpoint, result.summary
    if rank == 0:
        last = epochs[-1] if epochs else {}
        print(f"trained {args.model} ({config.preset}) on {len(data.frames)} frames of {args.targets}: {len(epochs)} epochs, "
              f"final loss {last.get('loss', float('nan')):.4f}, {seconds:.1f} s")
        print(f"checkpoint: {checkpoint}")
        print(f"summary:    {summary_path}")
    return 0




def _config_file(path: str) -> Any:
    from cm3d_pipeline.training.config import TrainingConfig
    from cm3d_pipeline.training.errors import TrainingDataError

    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise TrainingDataError(f"--config {path}: cannot be read as JSON ({exc})") from exc
    if isinstance(doc, dict) and "config" in doc and isinstance(doc["config"], dict):
        doc = doc["config"]  # a train.json
    if not isinstance(doc, dict):
        raise TrainingDataError(f"--config {path}: expected a JSON object (a TrainingConfig dict or a train.json)")
    return TrainingConfig.from_dict(doc)


def _frames_file(path: str) -> list[Any]:
    """Frames from {"scene": [indices]} JSON."""
    from cm3d_pipeline.training.errors import TrainingDataError
    from cm3d_pipeline.training.frames import FrameRef

    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise TrainingDataError(f"--frames {path}: cannot be read as JSON ({exc})") from exc
    if not isinstance(doc, dict) or not all(isinstance(v, list) and all(isinstance(i, int) for i in v) for v in doc.values()):
        raise TrainingDataError(f'--frames {path}: expected {{"scene": [keyframe indices, ...]}}')
    return [FrameRef(scene, i) for scene, indices in doc.items() for i in indices]


# -- cm3d predict -------------------------------------------------------------------------------
def add_predict_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the `cm3d predict` options."""
    parser.add_argument("--checkpoint", required=True, metavar="CKPT",
                        help="a checkpoint written by cm3d train (of any --model: the checkpoint says which)")
    parser.add_argument("--logs", required=True, metavar="LOG_DIR", help="folder or URL (s3://bucket/logs) of <scene>.mcap sensor logs")
    parser.add_argument("--labels", metavar="LABEL_ROOT",
                        help="the label store (needed when the model reads the stored lidar_sweeps)")
    parser.add_argument("--scenes", metavar="A,B", help="comma-separated scenes (default: every log in LOG_DIR)")
    parser.add_argument("--out", required=True, metavar="PRED.json", help="nuScenes results JSON to write")
    parser.add_argument("--gt-out", metavar="GT.json",
                        help="also write the same samples' ground truth (from the logs) in the cm3d eval --gt format")
    parser.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    parser.add_argument("--batch-size", type=int, default=1, help="frames per forward pass (default 1)")


def run_predict(args: argparse.Namespace, *, stream: TextIO | None = None) -> int:
    """Predict every keyframe of the chosen scenes and write the results JSON."""
    import pyarrow as pa

    from cm3d_pipeline.evaluation.results_json import boxes_to_ground_truth, boxes_to_results, write_json_atomic
    from cm3d_pipeline.labelstore import LabelStore
    from cm3d_pipeline.scenes import discover_logs
    from cm3d_pipeline.training.errors import TrainingDataError
    from cm3d_pipeline.training.frames import FrameReader
    from cm3d_pipeline.training.predict import load_detector, predict_frames

    out = stream if stream is not None else sys.stdout
    detector = load_detector(args.checkpoint, args.device)
    scenes = _scenes(args.scenes) or sorted(discover_logs(args.logs))
    if not scenes:
        raise TrainingDataError(f"{args.logs}: no <scene>.mcap logs to predict")
    reader = FrameReader(args.logs, detector.config.data, labels=LabelStore(args.labels) if args.labels else None)
    frames = [ref for scene in scenes for ref in reader.frames(scene)]
    samples = [reader.sample(ref) for ref in frames]
    tables = predict_frames(detector, reader, frames, batch_size=max(1, args.batch_size))
    boxes = pa.concat_tables(tables.values())
    meta = {"use_camera": detector.uses_camera, "use_lidar": detector.uses_lidar, "use_radar": False, "use_map": False,
            "use_external": False}
    write_json_atomic(args.out, boxes_to_results(boxes, samples, meta=meta))
    out.write(f"{detector.kind}: {boxes.num_rows} boxes over {len(frames)} keyframes of {len(scenes)} scenes -> {args.out}\n")
    if args.gt_out:
        gt = _ground_truth(reader, scenes)
        write_json_atomic(args.gt_out, boxes_to_ground_truth(gt, samples))
        out.write(f"ground truth of the same samples ({gt.num_rows} boxes) -> {args.gt_out}\n")
    reader.close()
    return 0


def _ground_truth(reader: Any, scenes: list[str]) -> Any:
    import pyarrow as pa

    from cm3d_pipeline.training.errors import TrainingDataError

    tables = []
    for scene in scenes:
        log = reader.log(scene)
        if not log.info.has_annotations:
            raise TrainingDataError(f"--gt-out: scene {scene} ({log.path}) has no ground-truth annotations")
        tables += [log.annotations(i) for i in range(log.num_keyframes)]
    return pa.concat_tables([t for t in tables if t is not None])
