"""Loading transformers models the way users run them: local weights directories, offline.

Shared by the grounding-dino and owlv2 detectors and the sam segmenter. transformers and torch
are imported only here, when a backend is built, so the package imports without the extra.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import re
from pathlib import Path
from types import ModuleType
from typing import Any

from cm3d_pipeline.errors import MissingExtraError
from cm3d_pipeline.labeling.detectors.errors import ModelWeightsError

# Files every transformers weights directory needs: each entry is a set of alternatives.
MODEL_FILES: tuple[tuple[str, ...], ...] = (
    ("config.json",),
    ("model.safetensors", "model.safetensors.index.json", "pytorch_model.bin"),
    ("processor_config.json", "preprocessor_config.json"),
)
_HUB_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")


def require_transformers(purpose: str) -> ModuleType:
    """Import transformers (and torch), or raise MissingExtraError naming the pip install."""
    for module in ("torch", "transformers"):
        try:
            importlib.import_module(module)
        except ImportError as exc:
            raise MissingExtraError(module, "transformers", purpose) from exc
    # No torch.set_flush_denormal here: it changes the FPU mode of the whole process (it crashed
    # scipy's KD-tree later in the same process). Random-weight test models set it in a fixture.
    return importlib.import_module("transformers")


def resolve_device(device: str) -> str:
    """"auto" -> "cuda" when a GPU is visible, else "cpu"; other values pass through."""
    if device != "auto":
        return device
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def resolve_weights(backend: str, weights: str, extra_files: tuple[tuple[str, ...], ...] = ()) -> tuple[str, bool]:
    """Where to load a backend's weights from, checked before any loading.

    Args:
        backend: backend name for messages.
        weights: a local directory, or a hub id ("org/name") where the machine has internet.
        extra_files: further required file alternatives (tokenizer files) beyond MODEL_FILES.

    Returns:
        (path or hub id, local_files_only).

    Raises:
        ModelWeightsError: empty setting, a missing directory, a directory lacking files, or a
            hub id while HF_HUB_OFFLINE is set.
    """
    if not weights:
        raise ModelWeightsError(backend, "<unset>", hint="set the resource's `weights` to a local model directory")
    path = Path(weights).expanduser()
    if path.is_dir():
        missing = [" or ".join(alts) for alts in MODEL_FILES + extra_files if not any((path / a).is_file() for a in alts)]
        if missing:
            raise ModelWeightsError(backend, path, missing)
        return str(path), True
    if _HUB_ID.match(weights) and not path.exists():
        if os.environ.get("HF_HUB_OFFLINE", "0") not in ("", "0"):
            raise ModelWeightsError(backend, weights, hint="it is neither a local directory nor loadable as a hub id with HF_HUB_OFFLINE set")
        return weights, False
    raise ModelWeightsError(backend, path)


def load_pretrained(cls: Any, source: str, local_only: bool, device: str) -> Any:
    """`cls.from_pretrained(source)` in eval mode on `device`. `cls` is a concrete transformers class,
    never an Auto class: code a model folder ships (config `auto_map`) is never imported or run."""
    return cls.from_pretrained(source, local_files_only=local_only).to(device).eval()


def inference_autocast(device: str) -> contextlib.AbstractContextManager:
    """Mixed precision for inference on CUDA (bf16 where the card supports it, else fp16); a no-op
    context on CPU, where autocast would only slow the float32 kernels down."""
    if not str(device).startswith("cuda"):
        return contextlib.nullcontext()
    import torch

    dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return torch.autocast("cuda", dtype=dtype)
