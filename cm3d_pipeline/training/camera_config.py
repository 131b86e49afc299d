"""The camera branch of the BEVFusion students: image backbone, neck, depth bins and BEV sizes.

One frozen `CameraConfig` sits beside the `TrainingConfig` (which keeps owning the LiDAR grid,
the BEV backbone, the head and the schedule). The dataclass defaults are BEVFusion's published
nuScenes camera settings (mit-han-lab/bevfusion,
`configs/nuscenes/det/transfusion/secfpn/camera+lidar/swint_v0p075/convfuser.yaml` and the
defaults it inherits): 256 x 704 images, neck features of 256 channels at stride 8 (32 x 88
cells), depth bins 1-60 m every 0.5 m (118 bins), 80 context and BEV channels, a 256-channel
conv fuser. BEVFusion's Swin-T image backbone is replaced by a ResNet-18-shaped one written here
(no torchvision), and its camera BEV grid by the LiDAR pillar grid (see `bev_downsample`).
Presets are JSON files of overrides of the defaults in `cm3d_pipeline/data/camera_presets/`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any, Literal

from cm3d_pipeline import config_codec
from cm3d_pipeline.training.config import GridConfig, TrainingConfigError

# The detector kinds (trainer, predictor, `cm3d train --model`); defined here, beside the camera
# config the camera kinds need, so that the command line can list them without importing torch.
ModelKind = Literal["centerpoint", "bevfusion", "bevfusion-c"]
MODEL_KINDS: tuple[str, ...] = ("centerpoint", "bevfusion", "bevfusion-c")
CAMERA_MODELS: tuple[str, ...] = ("bevfusion", "bevfusion-c")


def model_kinds(text: str) -> list[str]:
    """A comma-separated list of model kinds, checked and ordered: known kinds, each once,
    CenterPoint among them (its chain owns the split and the LiDAR checkpoint BEVFusion starts
    from) and first.

    Raises:
        ValueError: what is wrong with the list (the caller names the option or variable).
    """
    models = [m.strip() for m in text.split(",") if m.strip()]
    unknown = [m for m in models if m not in MODEL_KINDS]
    if unknown:
        raise ValueError(f"unknown model {unknown[0]!r}; available: {', '.join(MODEL_KINDS)}")
    if len(set(models)) != len(models):
        raise ValueError(f"{text!r} names a model twice")
    if "centerpoint" not in models:
        raise ValueError(f"{text!r} must include centerpoint: its chain makes the split and the LiDAR "
                         "checkpoint the camera models are compared on and start from")
    return ["centerpoint"] + [m for m in models if m != "centerpoint"]

_require = TrainingConfigError.require
_PRESET_FOLDER = "camera_presets"
STEM_STRIDE = 4  # the ResNet stem: a stride-2 7x7 conv and a stride-2 max-pool


@dataclass(frozen=True)
class CameraConfig:
    """Sizes of the camera branch.

    Attributes:
        preset: name of the preset this config started from ("nuscenes", "tiny").
        image_size: (H, W) pixels of the (augmented) network input; must be a whole number of
            neck cells.
        backbone_channels: channels of each ResNet stage (the stem has the first stage's).
        backbone_blocks: BasicBlocks per stage; stage i has stride 4 * 2**i.
        neck_channels: channels of the FPN neck's one output map.
        neck_stride: image pixels per neck cell; the neck fuses every stage at this stride or
            coarser (8: the stride 8, 16 and 32 stages; 16: the stride 16 and 32 stages).
        depth_bins_m: (d_min, d_max, d_step); bin k is the depth d_min + k * d_step along the
            optical axis, for every k with that depth below d_max (torch.arange semantics:
            118 bins for 1-60 m at 0.5 m).
        context_channels: channels C lifted per depth bin (LSS's context features).
        bev_downsample: the camera features are pooled on a grid this many times finer than the
            LiDAR pillar canvas and brought back by a stride-`bev_downsample` conv block
            (BEVFusion pools at 0.3 m and downsamples by 2); 1 pools straight onto the canvas grid.
        bev_channels: channels of the camera branch's BEV map (on the LiDAR canvas grid).
        fuser_channels: output of BEVFusion's 3x3 conv fuser over the concatenated LiDAR and
            camera canvases (unused by the camera-only model).
        augment_resize_range: training-time image augmentation: each camera's image, already
            scaled to fit `image_size`'s width, is resized again by a factor drawn uniformly in
            this range before the crop ((1, 1) = off; BEVFusion's resize_lim [0.38, 0.55] around
            its test-time 0.48 is (0.79, 1.15) in these terms).
        augment_flip: training-time horizontal image flip with probability 0.5 per camera
            (folded into K, so the geometry stays exact).
        augment_rotate_deg: training-time in-plane rotation of each camera's augmented image about
            its centre by an angle drawn uniformly in this range, degrees (BEVFusion's
            augment2d.rotate [-5.4, 5.4], the nuscenes preset's; (0, 0) = off, the default), folded
            into K like the others.
        backbone_weights: a local torch file holding a state_dict of the image backbone (what
            `torch.save(backbone.state_dict(), path)` writes for these backbone sizes, e.g. converted
            ImageNet weights), loaded when a training run starts, before `init`'s weights (which win
            where they fit); "" = random initialisation. Prediction never reads it: the checkpoint
            holds the trained weights.
        depth_loss_weight: weight of the LiDAR depth supervision of the depth bins (BEVDepth's
            idea): during training, each image-feature cell that a LiDAR point of its frame falls
            in gets the cross-entropy of its depth distribution against the bin of the nearest
            such point, averaged over those cells and added to the loss (term "depth"); 0 = off
            (LSS and BEVFusion learn depth from the detection loss alone).
    """

    preset: str = "nuscenes"
    image_size: tuple[int, int] = (256, 704)
    backbone_channels: tuple[int, ...] = (64, 128, 256, 512)
    backbone_blocks: tuple[int, ...] = (2, 2, 2, 2)
    neck_channels: int = 256
    neck_stride: int = 8
    depth_bins_m: tuple[float, float, float] = (1.0, 60.0, 0.5)
    context_channels: int = 80
    bev_downsample: int = 1
    bev_channels: int = 80
    fuser_channels: int = 256
    augment_resize_range: tuple[float, float] = (0.79, 1.15)
    augment_flip: bool = True
    augment_rotate_deg: tuple[float, float] = (0.0, 0.0)  # off: a checkpoint written before the field reads back as trained
    backbone_weights: str = ""
    depth_loss_weight: float = 0.0

    def __post_init__(self) -> None:
        h_w = self.image_size
        _require(len(h_w) == 2 and min(h_w) >= 1, "camera.image_size", h_w, "must be (H, W) positive pixels")
        n = len(self.backbone_channels)
        _require(n >= 2 and len(self.backbone_blocks) == n, "camera.backbone_channels/backbone_blocks",
                 (self.backbone_channels, self.backbone_blocks), "need the same number (>= 2) of stages")
        _require(min(self.backbone_channels) >= 1, "camera.backbone_channels", self.backbone_channels, "must be >= 1")
        _require(min(self.backbone_blocks) >= 1, "camera.backbone_blocks", self.backbone_blocks, "must be >= 1")
        strides = self.backbone_strides
        _require(self.neck_stride in strides[:-1], "camera.neck_stride", self.neck_stride,
                 f"must be the stride of a backbone stage other than the last ({', '.join(map(str, strides[:-1]))})")
        _require(h_w[0] % self.neck_stride == 0 and h_w[1] % self.neck_stride == 0, "camera.image_size", h_w,
                 f"must be a whole number of neck cells (a multiple of neck_stride {self.neck_stride})")
        d = self.depth_bins_m
        _require(len(d) == 3 and 0 < d[0] < d[1] and d[2] > 0, "camera.depth_bins_m", d,
                 "must be (d_min, d_max, d_step) with 0 < d_min < d_max and d_step > 0")
        lo_hi = self.augment_resize_range
        _require(len(lo_hi) == 2 and 0 < lo_hi[0] <= lo_hi[1], "camera.augment_resize_range", lo_hi,
                 "must be (low, high) factors with 0 < low <= high")
        rot = self.augment_rotate_deg
        _require(len(rot) == 2 and -45.0 <= rot[0] <= rot[1] <= 45.0, "camera.augment_rotate_deg", rot,
                 "must be (low, high) degrees with -45 <= low <= high <= 45")
        _require(self.depth_loss_weight >= 0, "camera.depth_loss_weight", self.depth_loss_weight, "must be >= 0")
        for name in ("neck_channels", "context_channels", "bev_channels", "fuser_channels", "bev_downsample"):
            _require(getattr(self, name) >= 1, f"camera.{name}", getattr(self, name), "must be >= 1")

    @property
    def backbone_strides(self) -> tuple[int, ...]:
        """Image pixels per cell of each backbone stage's output (4, 8, 16, 32 for four stages)."""
        return tuple(STEM_STRIDE * 2 ** i for i in range(len(self.backbone_channels)))

    @property
    def neck_stages(self) -> tuple[int, ...]:
        """Indices of the backbone stages the neck fuses (those at neck_stride or coarser)."""
        return tuple(i for i, s in enumerate(self.backbone_strides) if s >= self.neck_stride)

    @property
    def feature_size(self) -> tuple[int, int]:
        """(fh, fw) cells of the neck's map (32 x 88 for 256 x 704 at stride 8)."""
        return (self.image_size[0] // self.neck_stride, self.image_size[1] // self.neck_stride)

    @property
    def num_depth_bins(self) -> int:
        """D, the number of depth bins."""
        d_min, d_max, step = self.depth_bins_m
        return int(math.ceil((d_max - d_min) / step - 1e-9))

    @property
    def depth_values_m(self) -> tuple[float, ...]:
        """The depth of each bin along the optical axis: d_min + k * d_step, k < num_depth_bins."""
        d_min, _, step = self.depth_bins_m
        return tuple(d_min + k * step for k in range(self.num_depth_bins))

    def pool_grid(self, grid: GridConfig) -> GridConfig:
        """The grid the camera features are pooled on: the LiDAR grid's range, cells `bev_downsample` times finer."""
        sx, sy = grid.pillar_size_m
        k = self.bev_downsample
        return GridConfig(point_range_m=grid.point_range_m, pillar_size_m=(sx / k, sy / k),
                          max_points_per_pillar=grid.max_points_per_pillar,
                          max_pillars_train=grid.max_pillars_train, max_pillars_test=grid.max_pillars_test)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-serialisable dict (tuples become lists)."""
        return config_codec.to_plain(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "CameraConfig":
        """Inverse of to_dict; unknown keys raise TrainingConfigError."""
        return config_codec.from_plain(cls, data, TrainingConfigError)

    def with_overrides(self, **fields: Any) -> "CameraConfig":
        """A copy with fields replaced, e.g. with_overrides(neck_stride=16)."""
        return config_codec.with_overrides(self, TrainingConfigError, **fields)


def camera_preset_names() -> list[str]:
    """Names of the shipped camera presets."""
    return config_codec.preset_names(_PRESET_FOLDER)


def default_camera_preset(training_preset: str) -> str:
    """The camera preset a camera model gets when none is named: "tiny" with the tiny training preset, else "nuscenes"."""
    return "tiny" if training_preset == "tiny" and "tiny" in camera_preset_names() else "nuscenes"


def load_camera_preset(name: str) -> CameraConfig:
    """The named camera preset: a JSON file of overrides of the CameraConfig defaults.

    Raises:
        TrainingConfigError: an unknown preset name, or a file with unknown or invalid fields.
    """
    overrides = config_codec.preset_overrides(_PRESET_FOLDER, name, TrainingConfigError, "camera preset")
    data = CameraConfig().to_dict()
    unknown = sorted(set(overrides) - set(data))
    if unknown:
        raise TrainingConfigError(f"{name}.json:{unknown[0]}", overrides[unknown[0]], "unknown field")
    data.update(overrides)
    data["preset"] = name
    return CameraConfig.from_dict(data)
