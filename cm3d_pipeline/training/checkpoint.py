"""Checkpoints: atomic writes, `weights_only` reads, and initialisation from another checkpoint.

A checkpoint is a dict of tensors and plain values, so `read_checkpoint` loads it with
weights_only=True (checkpoints are untrusted files). It holds a format tag, the TrainingConfig as
a dict, completed epochs, model, optimiser, schedule and gradient-scaler states, the per-epoch
history and what the run was initialised from. Initialising from a checkpoint with another class set loads every layer
whose name and shape match; a head task is taken from the checkpoint's task with the same
classes, and tasks without one are re-initialised and reported by layer name.

The model kind is the `model_kind` entry ("centerpoint", "bevfusion", "bevfusion-c"; the
`model` entry is the state dict) and a camera model's CameraConfig the `camera_config` entry;
a checkpoint without them (written before camera models existed) is a CenterPoint.
Initialising across kinds works the same way: a BEVFusion started from a CenterPoint
checkpoint takes its pillar encoder, BEV backbone, neck and head where the shapes match (the
backbone's first conv differs when the fuser's channels differ from the pillar features') and
keeps its camera branch and fuser fresh; the report lists both.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from cm3d_pipeline.atomic import atomic_write
from cm3d_pipeline.errors import ConfigValueError
from cm3d_pipeline.training.camera_config import MODEL_KINDS, CameraConfig
from cm3d_pipeline.training.config import TrainingConfig
from cm3d_pipeline.training.errors import CheckpointError
from cm3d_pipeline.training.fusion import model_kind_of

logger = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "cm3d-centerpoint"
FORMAT_VERSION = 1


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> Path:
    """Write a checkpoint atomically (temporary file, then rename)."""
    doc = {"format": CHECKPOINT_FORMAT, "format_version": FORMAT_VERSION, **payload}
    return atomic_write(path, lambda tmp: torch.save(doc, tmp))


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a checkpoint onto the CPU with `weights_only=True` and check its format.

    Raises:
        CheckpointError: missing, unreadable, not a cm3d detector checkpoint, or a bad config.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(path, "no such file")
    try:
        doc = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises pickle, zip and runtime errors for damaged files
        raise CheckpointError(path, f"cannot be read ({type(exc).__name__}: {str(exc).splitlines()[0][:200]})") from exc
    if not isinstance(doc, dict) or doc.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(path, f"not a cm3d detector checkpoint (format {doc.get('format') if isinstance(doc, dict) else None!r})")
    if doc.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(path, f"format version {doc.get('format_version')} is not supported (expected {FORMAT_VERSION})")
    for key in ("config", "model", "epoch"):
        if key not in doc:
            raise CheckpointError(path, f"has no {key!r} entry")
    return doc


def checkpoint_config(doc: dict[str, Any], path: str | Path) -> TrainingConfig:
    """The TrainingConfig stored in a checkpoint."""
    try:
        return TrainingConfig.from_dict(doc["config"])
    except ConfigValueError as exc:
        raise CheckpointError(path, f"stored config is invalid ({exc})") from exc


def checkpoint_model_kind(doc: dict[str, Any], path: str | Path) -> str:
    """The model kind a checkpoint holds ("centerpoint" when it does not say: older checkpoints)."""
    kind = doc.get("model_kind", "centerpoint")
    if kind not in MODEL_KINDS:
        raise CheckpointError(path, f"holds an unknown model kind {kind!r} (known: {', '.join(MODEL_KINDS)})")
    return str(kind)


def checkpoint_camera_config(doc: dict[str, Any], path: str | Path) -> CameraConfig | None:
    """The CameraConfig stored in a camera model's checkpoint; None for CenterPoint."""
    kind = checkpoint_model_kind(doc, path)
    stored = doc.get("camera_config")
    if kind == "centerpoint":
        return None
    if not isinstance(stored, dict):
        raise CheckpointError(path, f"holds a {kind} model but no camera_config entry")
    try:
        return CameraConfig.from_dict(stored)
    except ConfigValueError as exc:
        raise CheckpointError(path, f"stored camera_config is invalid ({exc})") from exc


def require_model_kind(doc: dict[str, Any], path: str | Path, expected: str) -> None:
    """Raise CheckpointError (one line: the file and both kinds) unless the checkpoint holds an `expected` model."""
    kind = checkpoint_model_kind(doc, path)
    if kind != expected:
        raise CheckpointError(path, f"holds a {kind} model, not the {expected} model expected here")


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes (a checkpoint's identity in lineage records)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def architecture_differences(a: TrainingConfig, b: TrainingConfig) -> list[str]:
    """Dotted names of the architecture fields (grid, model, input sweeps) where two configs differ."""
    out: list[str] = []

    def walk(x: Any, y: Any, prefix: str) -> None:
        if isinstance(x, dict) and isinstance(y, dict):
            for k in sorted(set(x) | set(y)):
                walk(x.get(k), y.get(k), f"{prefix}.{k}" if prefix else k)
        elif x != y:
            out.append(f"{prefix} ({y} in the checkpoint, {x} here)")

    walk(a.architecture(), b.architecture(), "")
    return out


@dataclass
class InitReport:
    """What `initialise_from` did.

    Attributes:
        path, sha256: the source checkpoint.
        loaded: number of tensors copied.
        reinitialised: tensors (state-dict names) kept at their fresh initialisation.
        unused: checkpoint tensors with no place in this model.
        task_map: for each head task of this model, the checkpoint task it was loaded from (or None).
        loaded_layers: layers (tensor names without .weight/.bias/...) whose tensors were all copied.
        model, source_model: the kinds of this model and of the checkpoint's.
    """

    path: str
    sha256: str
    loaded: int = 0
    reinitialised: list[str] = field(default_factory=list)
    unused: list[str] = field(default_factory=list)
    task_map: list[int | None] = field(default_factory=list)
    loaded_layers: list[str] = field(default_factory=list)
    model: str = "centerpoint"
    source_model: str = "centerpoint"

    @property
    def reinitialised_layers(self) -> list[str]:
        """Layers with at least one re-initialised tensor, in model order."""
        return _layers(self.reinitialised)

    def to_dict(self) -> dict[str, Any]:
        return {"path": self.path, "sha256": self.sha256, "model": self.model, "source_model": self.source_model,
                "loaded_tensors": self.loaded, "loaded_layers": self.loaded_layers,
                "reinitialised": self.reinitialised, "reinitialised_layers": self.reinitialised_layers,
                "unused": self.unused, "task_map": self.task_map}


def initialise_from(model: nn.Module, path: str | Path, config: TrainingConfig) -> InitReport:
    """Load the matching weights of another checkpoint into `model` (built for `config`).

    Raises:
        CheckpointError: the checkpoint's grid, network sizes or input sweeps differ (it is from
            another preset), naming the fields.
    """
    doc = read_checkpoint(path)
    other = checkpoint_config(doc, path)
    diff = architecture_differences(config, other)
    if diff:
        raise CheckpointError(path, f"was trained with preset {other.preset!r} and a different architecture than preset "
                                    f"{config.preset!r}: {'; '.join(diff[:4])}")
    report = InitReport(path=str(path), sha256=file_sha256(path), model=model_kind_of(model),
                        source_model=checkpoint_model_kind(doc, path))
    source: dict[str, torch.Tensor] = doc["model"]
    target = model.state_dict()
    task_of = {tuple(g): i for i, g in enumerate(other.data.task_groups)}
    report.task_map = [task_of.get(tuple(g)) for g in config.data.task_groups]
    merged = dict(target)
    used: set[str] = set()
    for name, tensor in target.items():
        src_name = _source_name(name, report.task_map)
        src = source.get(src_name) if src_name is not None else None
        if src is not None and tuple(src.shape) == tuple(tensor.shape):
            merged[name] = src.to(tensor.dtype)
            used.add(src_name)
            report.loaded += 1
        else:
            report.reinitialised.append(name)
    report.unused = sorted(set(source) - used)
    fresh = set(report.reinitialised_layers)
    report.loaded_layers = [layer for layer in _layers(list(target)) if layer not in fresh]
    model.load_state_dict(merged)
    if report.reinitialised:
        logger.info("initialised %s from the %s checkpoint %s: %d tensors loaded (%s), %d re-initialised (%s)",
                    report.model, report.source_model, path, report.loaded, _modules(report.loaded_layers, target),
                    len(report.reinitialised), _modules(report.reinitialised_layers, target))
    return report


def _modules(layers: list[str], state: dict[str, torch.Tensor]) -> str:
    """Layers named compactly: a top-level module all of whose layers are listed as "name.*"."""
    every = _layers(list(state))
    listed = set(layers)
    out: list[str] = []
    for top in dict.fromkeys(layer.split(".", 1)[0] for layer in layers):
        own = [layer for layer in every if layer.split(".", 1)[0] == top]
        out += [f"{top}.*"] if all(layer in listed for layer in own) else [layer for layer in own if layer in listed]
    return ", ".join(out) if out else "none"


def _source_name(name: str, task_map: list[int | None]) -> str | None:
    """The checkpoint's name for a tensor: head task i maps to the checkpoint task with its classes."""
    prefix = "head.tasks."
    if not name.startswith(prefix):
        return name
    index, _, rest = name[len(prefix):].partition(".")
    source = task_map[int(index)] if int(index) < len(task_map) else None
    return None if source is None else f"{prefix}{source}.{rest}"


def _layers(names: list[str]) -> list[str]:
    """Layer names (tensor names without the final .weight/.bias/... part), in order, once each."""
    return list(dict.fromkeys(n.rsplit(".", 1)[0] for n in names))
