"""`BoxSet`: boxes of many samples as columns, the container every evaluation step works on.

Rows keep the order of the file they came from (sample order, then list order): the nuScenes
protocol breaks score ties by that order, so every operation here preserves it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cm3d_pipeline.evaluation.errors import EvaluationInputError


def yaw_from_quaternions(rotation_wxyz: ArrayLike) -> NDArray[np.float64]:
    """Yaw about +z of scalar-first quaternions, shape (N, 4) -> (N,), radians.

    The heading of the rotated x axis, atan2(2(wz + xy), w^2 + x^2 - y^2 - z^2). The homogeneous
    form is exact for non-unit quaternions (the devkit normalises first; same angle), correct
    with pitch and roll (METHOD.md section 4), and gives 0 for the zero quaternion like the devkit.
    """
    q = np.asarray(rotation_wxyz, dtype=np.float64).reshape(-1, 4)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.arctan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z)


@dataclass(frozen=True, eq=False)
class BoxSet:
    """Boxes of a set of samples, one row per box, global frame.

    Attributes:
        sample_tokens: Every sample of the set, in file order, including samples with no boxes.
        sample_index: (N,) int64, row -> index into `sample_tokens`.
        translation: (N, 3) float64 box centre, metres, global frame.
        size_wlh: (N, 3) float64 width, length, height in metres (nuScenes order), all > 0.
        yaw: (N,) float64 heading about +z from +x, radians.
        velocity: (N, 2) float64 vx, vy in m/s, global frame; NaN where unknown (ground truth).
        detection_name: (N,) str class of the box as evaluated.
        detection_score: (N,) float64 confidence; -1 for ground truth.
        attribute_name: (N,) str nuScenes attribute, "" when none.
        num_pts: (N,) int64 LiDAR + radar points in the box; -1 when unknown (predictions).
        original_name: (N,) str class before any relabelling (class-agnostic evaluation);
            selects the per-class rules such as the barrier's 180-degree yaw period.
    """

    sample_tokens: tuple[str, ...]
    sample_index: NDArray[np.int64]
    translation: NDArray[np.float64]
    size_wlh: NDArray[np.float64]
    yaw: NDArray[np.float64]
    velocity: NDArray[np.float64]
    detection_name: NDArray[np.str_]
    detection_score: NDArray[np.float64]
    attribute_name: NDArray[np.str_]
    num_pts: NDArray[np.int64]
    original_name: NDArray[np.str_]

    def __post_init__(self) -> None:
        n = len(self.sample_index)
        shapes = {
            "translation": (n, 3), "size_wlh": (n, 3), "yaw": (n,), "velocity": (n, 2),
            "detection_name": (n,), "detection_score": (n,), "attribute_name": (n,),
            "num_pts": (n,), "original_name": (n,),
        }
        for name, shape in shapes.items():
            if getattr(self, name).shape != shape:
                raise EvaluationInputError(
                    "BoxSet", f"column has shape {getattr(self, name).shape}, expected {shape}", field=name
                )
        if n and (self.sample_index.min() < 0 or self.sample_index.max() >= len(self.sample_tokens)):
            raise EvaluationInputError("BoxSet", "sample_index out of range", field="sample_index")

    @classmethod
    def create(
        cls,
        sample_tokens: Sequence[str],
        sample_index: ArrayLike,
        translation: ArrayLike,
        size_wlh: ArrayLike,
        yaw: ArrayLike,
        detection_name: ArrayLike,
        *,
        velocity: ArrayLike | None = None,
        detection_score: ArrayLike | None = None,
        attribute_name: ArrayLike | None = None,
        num_pts: ArrayLike | None = None,
        original_name: ArrayLike | None = None,
    ) -> BoxSet:
        """Build a set from array-likes; omitted columns get the devkit's defaults.

        Defaults: velocity 0, score -1, attribute "", num_pts -1, original_name = detection_name.
        """
        index = np.asarray(sample_index, dtype=np.int64).reshape(-1)
        n = len(index)
        names = np.asarray(detection_name, dtype=np.str_).reshape(n)
        return cls(
            sample_tokens=tuple(sample_tokens),
            sample_index=index,
            translation=np.asarray(translation, dtype=np.float64).reshape(n, 3),
            size_wlh=np.asarray(size_wlh, dtype=np.float64).reshape(n, 3),
            yaw=np.asarray(yaw, dtype=np.float64).reshape(n),
            velocity=_or_default(velocity, np.zeros((n, 2))).astype(np.float64).reshape(n, 2),
            detection_name=names,
            detection_score=_or_default(detection_score, np.full(n, -1.0)).astype(np.float64).reshape(n),
            attribute_name=_or_default(attribute_name, np.full(n, "")).astype(np.str_).reshape(n),
            num_pts=_or_default(num_pts, np.full(n, -1)).astype(np.int64).reshape(n),
            original_name=names if original_name is None else np.asarray(original_name, np.str_).reshape(n),
        )

    def __len__(self) -> int:
        return len(self.sample_index)

    def select(self, rows: NDArray[np.bool_] | NDArray[np.int64]) -> BoxSet:
        """The rows given by a boolean mask or an index array (kept in the given order)."""
        return BoxSet(
            sample_tokens=self.sample_tokens,
            sample_index=self.sample_index[rows],
            translation=self.translation[rows],
            size_wlh=self.size_wlh[rows],
            yaw=self.yaw[rows],
            velocity=self.velocity[rows],
            detection_name=self.detection_name[rows],
            detection_score=self.detection_score[rows],
            attribute_name=self.attribute_name[rows],
            num_pts=self.num_pts[rows],
            original_name=self.original_name[rows],
        )

    def restrict_samples(self, tokens: Sequence[str]) -> BoxSet:
        """Only the samples in `tokens` (which become the set's samples, in that order)."""
        position = {token: i for i, token in enumerate(tokens)}
        remap = np.array([position.get(token, -1) for token in self.sample_tokens], dtype=np.int64)
        new_index = remap[self.sample_index] if len(self) else self.sample_index
        kept = self.select(new_index >= 0)
        return BoxSet(**{**kept.__dict__, "sample_tokens": tuple(tokens), "sample_index": new_index[new_index >= 0]})

    def relabel(self, name: str) -> BoxSet:
        """Every box as class `name`; `original_name` keeps the class it had."""
        return BoxSet(**{**self.__dict__, "detection_name": np.full(len(self), name)})

    def boxes_per_sample(self) -> NDArray[np.int64]:
        """(S,) number of rows of each sample in `sample_tokens`."""
        return np.bincount(self.sample_index, minlength=len(self.sample_tokens)).astype(np.int64)


def _or_default(value: ArrayLike | None, default: NDArray) -> NDArray:
    return default if value is None else np.asarray(value)
