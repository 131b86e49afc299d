"""Per-class box-size priors, read from data files (METHOD.md section 2: priors are data, not code)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.classes import CLASSES
from cm3d_pipeline.errors import Cm3dError

DATA_DIR = Path(__file__).resolve().parents[1] / "data"
PRIOR_FILES = {"llm": DATA_DIR / "shape_priors_llm.json", "dataset_mean": DATA_DIR / "shape_priors_dataset_mean.json"}


class ShapePriorError(Cm3dError):
    """A shape-prior file is missing, malformed, or lacks a class."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = str(path)
        super().__init__(f"shape priors {self.path}: {problem}")


@dataclass(frozen=True)
class ShapePriors:
    """Box sizes per class.

    Attributes:
        name: table name ("llm", "dataset_mean" or the file stem).
        wlh_m: class -> (width, length, height) in metres, all > 0.
    """

    name: str
    wlh_m: dict[str, tuple[float, float, float]]

    def lwh(self, classes: list[str] | NDArray) -> NDArray:
        """(B, 3) float64 length, width, height of each class (internal box order).

        Raises:
            ShapePriorError: a class has no prior.
        """
        out = np.empty((len(classes), 3), dtype=np.float64)
        for i, name in enumerate(classes):
            if name not in self.wlh_m:
                raise ShapePriorError(self.name, f"no prior for class {name!r}")
            w, l, h = self.wlh_m[name]
            out[i] = (l, w, h)
        return out


def load_shape_priors(table: str | Path = "llm") -> ShapePriors:
    """Read a prior table: "llm", "dataset_mean", or the path of a file with the same layout.

    The file holds {"priors": {class: [w, l, h]}} in metres (nuScenes [w, l, h] order) for all
    10 classes.

    Raises:
        ShapePriorError: the file is missing or malformed, a class is missing or a size <= 0.
    """
    path = PRIOR_FILES.get(str(table), Path(table))
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise ShapePriorError(path, f"cannot be read as JSON ({exc})") from exc
    priors = doc.get("priors") if isinstance(doc, dict) else None
    if not isinstance(priors, dict):
        raise ShapePriorError(path, "has no 'priors' object")
    missing = [c for c in CLASSES if c not in priors]
    if missing:
        raise ShapePriorError(path, f"lacks classes {missing}")
    wlh: dict[str, tuple[float, float, float]] = {}
    for name, size in priors.items():
        arr = np.asarray(size, dtype=np.float64)
        if arr.shape != (3,) or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
            raise ShapePriorError(path, f"class {name!r}: size must be three positive numbers [w, l, h], got {size!r}")
        wlh[name] = (float(arr[0]), float(arr[1]), float(arr[2]))
    return ShapePriors(name=str(doc.get("name", Path(path).stem)), wlh_m=wlh)
