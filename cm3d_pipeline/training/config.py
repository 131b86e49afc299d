"""Every parameter of the detector, its targets, augmentation and training (METHOD.md section 3).

One frozen `TrainingConfig` holds it all; derived sizes (BEV grid, head stride) are computed,
never restated. The dataclass defaults are the official CenterPoint-PointPillars nuScenes
config; presets are JSON files of nested overrides in `cm3d_pipeline/data/training_presets/`
(`nuscenes.json` is the defaults, `tiny.json` a coarse grid that learns the synthetic world on
two CPU cores). Configs round-trip through plain dicts for checkpoints, `train.json` and
Dagster metadata.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any, Literal

from cm3d_pipeline import config_codec
from cm3d_pipeline.classes import CLASS_INDEX
from cm3d_pipeline.errors import ConfigValueError
from cm3d_pipeline.labeling.config import NMS_THRESHOLDS_M2

PointsSource = Literal["log", "lidar_sweeps"]

# CenterPoint's nuScenes task groups: classes that share one heatmap head.
TASK_GROUPS: tuple[tuple[str, ...], ...] = (
    ("car",), ("truck", "construction_vehicle"), ("bus", "trailer"), ("barrier",),
    ("motorcycle", "bicycle"), ("pedestrian", "traffic_cone"),
)
# The official GT-AUG sample counts per class (copy-paste augmentation).
COPY_PASTE_COUNTS = {
    "car": 2, "truck": 3, "construction_vehicle": 7, "bus": 4, "trailer": 6, "barrier": 2,
    "motorcycle": 6, "bicycle": 6, "pedestrian": 2, "traffic_cone": 2,
}
# The box code: what the regression head predicts per object, in this order (documented once).
BOX_CODE = ("offset_x", "offset_y", "z", "log_length", "log_width", "log_height", "vx", "vy", "sin_yaw", "cos_yaw")
CODE_WEIGHTS = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2, 1.0, 1.0)


class TrainingConfigError(ConfigValueError):
    """A training parameter is out of range; the message names the field and the value."""

    config_name = "training config"


_require = TrainingConfigError.require
_PRESET_FOLDER = "training_presets"


@dataclass(frozen=True)
class GridConfig:
    """The pillar grid, in the keyframe LiDAR frame.

    Attributes:
        point_range_m: (x_min, y_min, z_min, x_max, y_max, z_max); points outside are dropped,
            boxes whose centre lies outside are not targets.
        pillar_size_m: (x, y) pillar size; the range must be a whole number of pillars.
        max_points_per_pillar: points beyond this many in one pillar are dropped (the keyframe's
            own sweep comes first, so the oldest points go first).
        max_pillars_train, max_pillars_test: per frame; the sparsest pillars are dropped first.
    """

    point_range_m: tuple[float, float, float, float, float, float] = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
    pillar_size_m: tuple[float, float] = (0.2, 0.2)
    max_points_per_pillar: int = 20
    max_pillars_train: int = 30000
    max_pillars_test: int = 60000

    def __post_init__(self) -> None:
        r = self.point_range_m
        _require(len(r) == 6 and r[0] < r[3] and r[1] < r[4] and r[2] < r[5], "grid.point_range_m", r,
                 "must be (x_min, y_min, z_min, x_max, y_max, z_max) with min < max")
        _require(len(self.pillar_size_m) == 2 and min(self.pillar_size_m) > 0, "grid.pillar_size_m", self.pillar_size_m,
                 "must be two positive sizes")
        for axis, size in zip((0, 1), self.pillar_size_m):
            cells = (r[axis + 3] - r[axis]) / size
            _require(abs(cells - round(cells)) < 1e-6, "grid.pillar_size_m", self.pillar_size_m,
                     f"range {r[axis]}..{r[axis + 3]} m is not a whole number of {size} m pillars")
        _require(self.max_points_per_pillar >= 1, "grid.max_points_per_pillar", self.max_points_per_pillar, "must be >= 1")
        _require(self.max_pillars_train >= 1 and self.max_pillars_test >= 1, "grid.max_pillars_train/test",
                 (self.max_pillars_train, self.max_pillars_test), "must be >= 1")

    @property
    def grid_shape(self) -> tuple[int, int]:
        """(nx, ny) pillars along x and y (512 x 512 for nuScenes)."""
        r = self.point_range_m
        return (int(round((r[3] - r[0]) / self.pillar_size_m[0])), int(round((r[4] - r[1]) / self.pillar_size_m[1])))


@dataclass(frozen=True)
class ModelConfig:
    """PillarFeatureNet, SECOND backbone, SECOND-FPN neck and CenterHead sizes.

    Attributes:
        pfn_filters: output channels of each PillarFeatureNet layer (the last gives the BEV channels).
        backbone_layers, backbone_strides, backbone_filters: per block, extra 3x3 convs after the
            strided one, its stride, its channels.
        upsample_strides: per block, the neck's resampling factor (0.5 = a stride-2 conv);
            every block must land on the same head stride.
        upsample_filters: per block, the neck's output channels (concatenated).
        head_shared_channels: the shared 3x3 conv of the CenterHead.
        head_channels, head_num_convs, head_final_kernel: each branch (heatmap, offset, z, size,
            rotation, velocity) is head_num_convs - 1 convs of head_channels and a final conv.
        heatmap_prior_bias: initial heatmap logit (-2.19: a prior probability of 0.1).
        batchnorm_momentum: running-statistics update rate of every BatchNorm (0.01 as the
            official config, for 100k-step schedules; short schedules need ~0.1 or the
            evaluation-mode statistics lag the weights).
    """

    pfn_filters: tuple[int, ...] = (64, 64)
    backbone_layers: tuple[int, ...] = (3, 5, 5)
    backbone_strides: tuple[int, ...] = (2, 2, 2)
    backbone_filters: tuple[int, ...] = (64, 128, 256)
    upsample_strides: tuple[float, ...] = (0.5, 1.0, 2.0)
    upsample_filters: tuple[int, ...] = (128, 128, 128)
    head_shared_channels: int = 64
    head_channels: int = 64
    head_num_convs: int = 2
    head_final_kernel: int = 3
    heatmap_prior_bias: float = -2.19
    batchnorm_momentum: float = 0.01

    def __post_init__(self) -> None:
        _require(0 < self.batchnorm_momentum <= 1, "model.batchnorm_momentum", self.batchnorm_momentum, "must be in (0, 1]")
        n = len(self.backbone_layers)
        lengths = (len(self.backbone_strides), len(self.backbone_filters), len(self.upsample_strides), len(self.upsample_filters))
        _require(n >= 1 and all(k == n for k in lengths), "model.backbone_*/upsample_*", lengths,
                 f"every per-block list needs {n} entries")
        _require(len(self.pfn_filters) >= 1 and min(self.pfn_filters) >= 2, "model.pfn_filters", self.pfn_filters, "must be >= 2 channels")
        _require(all(f % 2 == 0 for f in self.pfn_filters[:-1]), "model.pfn_filters", self.pfn_filters,
                 "all but the last layer must be even (half per point, half the pillar maximum)")
        _require(min(self.backbone_strides) >= 1, "model.backbone_strides", self.backbone_strides, "must be >= 1")
        _require(self.head_num_convs >= 1 and self.head_final_kernel % 2 == 1, "model.head_num_convs/head_final_kernel",
                 (self.head_num_convs, self.head_final_kernel), "need >= 1 convs and an odd kernel")
        strides = {round(s / u, 6) for s, u in zip(self.block_strides, self.upsample_strides)}
        _require(len(strides) == 1, "model.upsample_strides", self.upsample_strides,
                 f"blocks at strides {self.block_strides} do not reach one head stride ({sorted(strides)})")
        _require(abs(self.head_stride - round(self.head_stride)) < 1e-6 and self.head_stride >= 1,
                 "model.upsample_strides", self.upsample_strides, f"head stride {self.head_stride} must be a whole number")

    @property
    def block_strides(self) -> tuple[int, ...]:
        """Cumulative stride of each backbone block's output."""
        out, s = [], 1
        for stride in self.backbone_strides:
            s *= stride
            out.append(s)
        return tuple(out)

    @property
    def head_stride(self) -> int:
        """Pillars per head cell along each axis (4 for nuScenes: a 128 x 128 head)."""
        return int(round(self.block_strides[0] / self.upsample_strides[0]))


@dataclass(frozen=True)
class DataConfig:
    """What a training sample is made of.

    Attributes:
        task_groups: classes that share a heatmap head; their union is the detector's class set.
        points_source: "log" accumulates `num_sweeps` past sweeps from the sensor log;
            "lidar_sweeps" reads the stored `lidar_sweeps` asset (the labeling DAG's sweeps).
        num_sweeps: sweeps per frame when reading from the log (10 for nuScenes).
        ego_radius_m: points with |x|, |y| below this in their own sweep are the ego body.
        min_box_points: target boxes with a known point count below this are dropped (as
            CenterPoint drops nuScenes boxes without LiDAR points); -1 (unknown) is kept.
        cache_frames: keep decoded frames in memory after the first epoch (small sets only).
    """

    task_groups: tuple[tuple[str, ...], ...] = TASK_GROUPS
    points_source: PointsSource = "log"
    num_sweeps: int = 10
    ego_radius_m: float = 1.5
    min_box_points: int = 1
    cache_frames: bool = False

    def __post_init__(self) -> None:
        names = [c for group in self.task_groups for c in group]
        _require(len(names) >= 1 and all(len(g) >= 1 for g in self.task_groups), "data.task_groups", self.task_groups,
                 "needs at least one non-empty group")
        _require(len(set(names)) == len(names), "data.task_groups", self.task_groups, "a class appears twice")
        unknown = [c for c in names if c not in CLASS_INDEX]
        _require(not unknown, "data.task_groups", unknown, "unknown classes (expected nuScenes detection classes)")
        _require(self.points_source in ("log", "lidar_sweeps"), "data.points_source", self.points_source, "must be 'log' or 'lidar_sweeps'")
        _require(1 <= self.num_sweeps <= 50, "data.num_sweeps", self.num_sweeps, "must be in [1, 50]")
        _require(self.ego_radius_m >= 0, "data.ego_radius_m", self.ego_radius_m, "must be >= 0")

    @property
    def classes(self) -> tuple[str, ...]:
        """The detector's classes in head order."""
        return tuple(c for group in self.task_groups for c in group)


@dataclass(frozen=True)
class TargetConfig:
    """Heatmap and regression targets (CenterPoint's assigner).

    Attributes:
        max_objects: per frame; the nearest objects are kept when a frame has more.
        gaussian_min_overlap: CornerNet radius parameter.
        min_radius_cells: radius floor in head cells.
    """

    max_objects: int = 500
    gaussian_min_overlap: float = 0.1
    min_radius_cells: int = 2

    def __post_init__(self) -> None:
        _require(self.max_objects >= 1, "targets.max_objects", self.max_objects, "must be >= 1")
        _require(0 < self.gaussian_min_overlap < 1, "targets.gaussian_min_overlap", self.gaussian_min_overlap, "must be in (0, 1)")
        _require(self.min_radius_cells >= 0, "targets.min_radius_cells", self.min_radius_cells, "must be >= 0")


@dataclass(frozen=True)
class LossConfig:
    """Focal heatmap loss + weighted L1 regression.

    Attributes:
        focal_alpha, focal_beta: CornerNet exponents (2, 4).
        regression_weight: weight of the L1 term (0.25).
        code_weights: per BOX_CODE entry (velocity 0.2).
    """

    focal_alpha: float = 2.0
    focal_beta: float = 4.0
    regression_weight: float = 0.25
    code_weights: tuple[float, ...] = CODE_WEIGHTS

    def __post_init__(self) -> None:
        _require(len(self.code_weights) == len(BOX_CODE), "loss.code_weights", self.code_weights,
                 f"needs {len(BOX_CODE)} weights ({', '.join(BOX_CODE)})")
        _require(min(self.code_weights) >= 0 and self.regression_weight >= 0, "loss.code_weights/regression_weight",
                 (self.code_weights, self.regression_weight), "must be >= 0")


@dataclass(frozen=True)
class DecodeConfig:
    """Turning head outputs into boxes.

    Attributes:
        score_threshold: boxes at or below are dropped (0.1).
        pre_max_boxes: top-K per task before NMS (1000).
        post_max_boxes: boxes per frame after NMS (83, the nuScenes preset).
        peak_max_pool: keep only 3x3 local maxima of each heatmap (CenterNet's peak extraction;
            CenterPoint relies on NMS alone, which leaves neighbour-cell duplicates of small classes).
        nms_thresholds_m2: per-class circle NMS radii, squared metres (CenterPoint's).
    """

    score_threshold: float = 0.1
    pre_max_boxes: int = 1000
    post_max_boxes: int = 83
    peak_max_pool: bool = True
    nms_thresholds_m2: dict[str, float] = field(default_factory=lambda: dict(NMS_THRESHOLDS_M2))

    def __post_init__(self) -> None:
        _require(0 <= self.score_threshold < 1, "decode.score_threshold", self.score_threshold, "must be in [0, 1)")
        _require(self.pre_max_boxes >= 1 and self.post_max_boxes >= 1, "decode.pre/post_max_boxes",
                 (self.pre_max_boxes, self.post_max_boxes), "must be >= 1")
        _require(self.post_max_boxes <= 500, "decode.post_max_boxes", self.post_max_boxes, "the nuScenes protocol allows 500 per sample")


@dataclass(frozen=True)
class AugmentConfig:
    """Training augmentation; every transform is a switch.

    Attributes:
        rotate_rad: global rotation drawn uniformly in [-rotate_rad, rotate_rad] (0 = off).
        scale_range: global scale drawn uniformly in this range ((1, 1) = off).
        translate_std_m: global translation, normal with this std per axis (0 = off).
        flip_x, flip_y: mirror across the x axis / the y axis with probability 0.5 each.
        copy_paste: paste objects from a database of the training targets (GT-AUG); off for
            pseudo-label pre-training (it hurts with noisy labels), on for fine-tuning.
        copy_paste_counts: objects drawn per class per frame.
        copy_paste_min_points: database objects need at least this many points.
    """

    rotate_rad: float = math.pi / 4
    scale_range: tuple[float, float] = (0.9, 1.1)
    translate_std_m: float = 0.5
    flip_x: bool = True
    flip_y: bool = True
    copy_paste: bool = False
    copy_paste_counts: dict[str, int] = field(default_factory=lambda: dict(COPY_PASTE_COUNTS))
    copy_paste_min_points: int = 5

    def __post_init__(self) -> None:
        _require(0 <= self.rotate_rad <= math.pi, "augment.rotate_rad", self.rotate_rad, "must be in [0, pi]")
        lo, hi = self.scale_range
        _require(0 < lo <= hi, "augment.scale_range", self.scale_range, "needs 0 < low <= high")
        _require(self.translate_std_m >= 0, "augment.translate_std_m", self.translate_std_m, "must be >= 0")
        bad = {k: v for k, v in self.copy_paste_counts.items() if k not in CLASS_INDEX or v < 0}
        _require(not bad, "augment.copy_paste_counts", bad, "needs known classes and counts >= 0")
        _require(self.copy_paste_min_points >= 1, "augment.copy_paste_min_points", self.copy_paste_min_points, "must be >= 1")


@dataclass(frozen=True)
class OptimConfig:
    """Adam with decoupled weight decay and a one-cycle learning rate.

    Attributes:
        epochs: passes over the training frames.
        min_steps: train at least this many optimiser steps, raising the epochs when the frames
            are few (a small label budget gets a schedule long enough to learn; 0 = off).
        batch_size: frames per optimiser step over all processes (the global batch), so the same
            config trains the same model on 1 or N processes.
        lr_max, div_factor, pct_start, momentum_range: one-cycle schedule (lr from lr_max /
            div_factor up to lr_max over pct_start of the steps; Adam beta1 from max to min).
        weight_decay: decoupled (AdamW), 0.01.
        grad_clip_norm: max gradient norm (35).
        seed: seeds initialisation, data order and augmentation.
        num_workers: DataLoader worker processes (0 = load in the training process).
        mixed_precision: fp16 autocast with a gradient scaler on CUDA (ignored on CPU).
        sync_batchnorm: with several processes, batch statistics over the global batch.
    """

    epochs: int = 20
    min_steps: int = 0
    batch_size: int = 4
    lr_max: float = 1e-3
    div_factor: float = 10.0
    pct_start: float = 0.4
    momentum_range: tuple[float, float] = (0.95, 0.85)
    weight_decay: float = 0.01
    grad_clip_norm: float = 35.0
    seed: int = 0
    num_workers: int = 0
    mixed_precision: bool = True
    sync_batchnorm: bool = True

    def __post_init__(self) -> None:
        _require(self.epochs >= 1, "optim.epochs", self.epochs, "must be >= 1")
        _require(self.min_steps >= 0, "optim.min_steps", self.min_steps, "must be >= 0")
        _require(self.batch_size >= 1, "optim.batch_size", self.batch_size, "must be >= 1")
        _require(self.lr_max > 0 and self.div_factor >= 1, "optim.lr_max/div_factor", (self.lr_max, self.div_factor), "need lr > 0, div >= 1")
        _require(0 < self.pct_start < 1, "optim.pct_start", self.pct_start, "must be in (0, 1)")
        _require(self.weight_decay >= 0 and self.grad_clip_norm > 0, "optim.weight_decay/grad_clip_norm",
                 (self.weight_decay, self.grad_clip_norm), "need decay >= 0, clip > 0")
        _require(self.num_workers >= 0, "optim.num_workers", self.num_workers, "must be >= 0")


_PARTS: dict[str, type] = {
    "grid": GridConfig, "model": ModelConfig, "data": DataConfig, "targets": TargetConfig,
    "loss": LossConfig, "decode": DecodeConfig, "augment": AugmentConfig, "optim": OptimConfig,
}


@dataclass(frozen=True)
class TrainingConfig:
    """The detector, its data and its schedule.

    Attributes:
        preset: name of the preset this config started from ("nuscenes", "tiny").
    """

    preset: str = "nuscenes"
    grid: GridConfig = field(default_factory=GridConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    targets: TargetConfig = field(default_factory=TargetConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    decode: DecodeConfig = field(default_factory=DecodeConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)

    def __post_init__(self) -> None:
        nx, ny = self.grid.grid_shape
        s = self.model.head_stride
        _require(nx % s == 0 and ny % s == 0, "model.upsample_strides", self.model.upsample_strides,
                 f"grid {nx}x{ny} is not divisible by the head stride {s}")
        total = 1
        for stride in self.model.backbone_strides:
            total *= stride
        _require(nx % total == 0 and ny % total == 0, "model.backbone_strides", self.model.backbone_strides,
                 f"grid {nx}x{ny} is not divisible by the total backbone stride {total}")

    @property
    def classes(self) -> tuple[str, ...]:
        return self.data.classes

    def epochs_for(self, steps_per_epoch: int) -> int:
        """Epochs to run: `optim.epochs`, raised until `optim.min_steps` steps are reached."""
        needed = -(-self.optim.min_steps // max(1, steps_per_epoch))
        return max(self.optim.epochs, needed)

    @property
    def head_shape(self) -> tuple[int, int]:
        """(H, W) of the head's maps: rows along y, columns along x."""
        nx, ny = self.grid.grid_shape
        return (ny // self.model.head_stride, nx // self.model.head_stride)

    @property
    def head_cell_m(self) -> tuple[float, float]:
        """(x, y) size of one head cell in metres."""
        return (self.grid.pillar_size_m[0] * self.model.head_stride, self.grid.pillar_size_m[1] * self.model.head_stride)

    def architecture(self) -> dict[str, Any]:
        """What a checkpoint's weights depend on besides the classes: grid, model and input sweeps."""
        d = self.to_dict()
        return {"grid": d["grid"], "model": d["model"], "points_source": d["data"]["points_source"],
                "num_sweeps": d["data"]["num_sweeps"]}

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-serialisable dict (tuples become lists)."""
        return config_codec.to_plain(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "TrainingConfig":
        """Inverse of to_dict; unknown keys raise TrainingConfigError."""
        return config_codec.from_plain(cls, data, TrainingConfigError)

    def with_overrides(self, **dotted: Any) -> "TrainingConfig":
        """A copy with fields replaced, e.g. with_overrides(**{"optim.epochs": 5})."""
        return config_codec.with_overrides(self, TrainingConfigError, **dotted)

    @classmethod
    def preset_config(cls, name: str) -> "TrainingConfig":
        """The named preset (a JSON file of nested overrides of the defaults)."""
        overrides = config_codec.preset_overrides(_PRESET_FOLDER, name, TrainingConfigError)
        data = cls().to_dict()
        for part, values in overrides.items():
            if part == "preset":
                continue
            if part not in _PARTS or not isinstance(values, dict):
                raise TrainingConfigError(f"{name}.json:{part}", values, "unknown section")
            data[part].update(values)
        data["preset"] = name
        return cls.from_dict(data)


def preset_names() -> list[str]:
    """Names of the shipped presets."""
    return config_codec.preset_names(_PRESET_FOLDER)


