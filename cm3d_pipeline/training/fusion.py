"""BEVFusion (camera + LiDAR) and BEVFusion-C (camera only) students, composed from their parts.

Both put the camera features on the LiDAR pillar canvas grid (B, C, ny, nx) of the
`TrainingConfig` and then run CenterPoint's SecondBackbone, SecondFPN and CenterHead, so their
`DetectorOutput` has CenterPoint's map shapes (`config.head_shape`) and the existing targets,
losses and decoding apply unchanged. BEVFusion concatenates the pillar canvas and the camera
canvas and fuses them with one 3x3 conv + BN + ReLU (BEVFusion's ConvFuser) to
`camera_config.fuser_channels`; BEVFusion-C feeds the camera canvas to the backbone directly.

Camera branch: `ResNetBackbone` -> `ImageFPN` over the stages at `neck_stride` or coarser ->
`LSSViewTransform` pooled on `camera_config.pool_grid(config.grid)` and brought to the canvas
grid. Builders seed under `torch.random.fork_rng` as `build_centerpoint` does. Every BatchNorm
uses `config.model.batchnorm_momentum`.

The trainer and the predictor pick a model by its kind (`camera_config.ModelKind`: "centerpoint",
"bevfusion", "bevfusion-c") through one explicit table, `build_model`, and call it with the
inputs that kind takes through `forward_model`.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Callable, TypeVar, Union

import torch
from torch import Tensor, nn

from cm3d_pipeline.training.backbone import SecondBackbone, SecondFPN
from cm3d_pipeline.training.camera_config import CAMERA_MODELS, MODEL_KINDS, CameraConfig
from cm3d_pipeline.training.config import TrainingConfig, TrainingConfigError
from cm3d_pipeline.training.errors import TrainingDataError
from cm3d_pipeline.training.head import CenterHead, DetectorOutput
from cm3d_pipeline.training.image_backbone import ImageFPN, ResNetBackbone, load_image_backbone_weights
from cm3d_pipeline.training.model import CenterPoint, build_bev_decoder, build_centerpoint
from cm3d_pipeline.training.pillars import PillarFeatureNet, Pillarizer, scatter_to_bev
from cm3d_pipeline.training.view_transform import LSSViewTransform

M = TypeVar("M", bound=nn.Module)


@dataclass
class CameraInputs:
    """The camera half of a batch.

    Attributes:
        images: (B, Ncam, 3, H, W) float, normalised as the model was trained (the model applies
            no normalisation); a missing camera's image is never read.
        intrinsics: (B, Ncam, 3, 3) K of each augmented image (`view_transform.fold_image_augmentation`).
        T_lidar_from_camera: (B, Ncam, 4, 4) camera (OpenCV: x right, y down, z forward) to the
            keyframe LiDAR frame.
        bev_aug: (B, 4, 4) the LiDAR-frame augmentation applied to the frame's points and boxes
            (identity when none).
        camera_mask: (B, Ncam) bool, False where a camera is missing.
    """

    images: Tensor
    intrinsics: Tensor
    T_lidar_from_camera: Tensor
    bev_aug: Tensor
    camera_mask: Tensor

    def __post_init__(self) -> None:
        if self.images.dim() != 5 or self.images.shape[2] != 3:
            raise TrainingDataError(f"camera inputs: images must be (B, Ncam, 3, H, W), got {tuple(self.images.shape)}")
        B, N = self.images.shape[:2]
        expected = {"intrinsics": (B, N, 3, 3), "T_lidar_from_camera": (B, N, 4, 4), "bev_aug": (B, 4, 4), "camera_mask": (B, N)}
        for name, shape in expected.items():
            got = tuple(getattr(self, name).shape)
            if got != shape:
                raise TrainingDataError(f"camera inputs: {name} must be {shape} for images {tuple(self.images.shape)}, got {got}")

    @property
    def batch_size(self) -> int:
        return int(self.images.shape[0])

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) pixels."""
        return (int(self.images.shape[-2]), int(self.images.shape[-1]))

    def to(self, device: torch.device | str) -> "CameraInputs":
        return CameraInputs(*(getattr(self, f.name).to(device) for f in fields(self)))


class CameraBranch(nn.Module):
    """Images of every camera -> one BEV map per frame on the LiDAR canvas grid.

    Args:
        backbone: multi-scale image features.
        neck: fuses the backbone stages `neck_stages` (finest first) into one map.
        view_transform: lifts the neck's map and pools it onto the BEV grid.
        neck_stages: indices of the backbone outputs the neck takes.

    Forward: CameraInputs -> (B, view_transform.out_channels, ny, nx). The backbone runs only on
    the present cameras, so a missing camera's image (zeros, garbage, NaN) never reaches it or
    its BatchNorm statistics; a batch with no camera at all skips the branch and returns zeros
    (its parameters then get no gradient: DistributedDataParallel needs
    `find_unused_parameters=True` where such batches occur).
    """

    def __init__(self, backbone: ResNetBackbone, neck: ImageFPN, view_transform: LSSViewTransform,
                 neck_stages: tuple[int, ...]) -> None:
        super().__init__()
        self.backbone = backbone
        self.neck = neck
        self.view_transform = view_transform
        self.neck_stages = tuple(neck_stages)

    def image_features(self, images: Tensor) -> Tensor:
        """(N, C_neck, fh, fw) neck map of (N, 3, H, W) images."""
        stages = self.backbone(images)
        return self.neck([stages[i] for i in self.neck_stages])

    def forward(self, camera: CameraInputs) -> Tensor:
        return self.canvas_and_depth(camera, with_depth=False)[0]

    def canvas_and_depth(self, camera: CameraInputs, with_depth: bool) -> tuple[Tensor, Tensor | None]:
        """The BEV map and, with_depth, the view transform's depth logits (None without cameras)."""
        B, N = camera.images.shape[:2]
        mask = camera.camera_mask.to(torch.bool)
        valid = mask.reshape(-1)
        if not bool(valid.any()):
            nx, ny = self.view_transform.out_grid_shape
            return camera.images.new_zeros(B, self.view_transform.out_channels, ny, nx), None
        present = self.image_features(camera.images.flatten(0, 1)[valid])
        features = present.new_zeros(B * N, *present.shape[1:])
        features = features.index_put((torch.nonzero(valid).squeeze(1),), present)
        out = self.view_transform(features.view(B, N, *present.shape[1:]), camera.intrinsics, camera.T_lidar_from_camera,
                                  camera.image_size, camera.bev_aug, mask, return_depth=with_depth)
        return out if with_depth else (out, None)


class ConvFuser(nn.Module):
    """BEVFusion's fuser: concatenated BEV maps -> 3x3 conv + BN + ReLU."""

    def __init__(self, in_channels: int, out_channels: int, bn_momentum: float = 0.1) -> None:
        super().__init__()
        self.conv = nn.Sequential(nn.Conv2d(in_channels, out_channels, 3, padding=1, bias=False),
                                  nn.BatchNorm2d(out_channels, momentum=bn_momentum), nn.ReLU(inplace=True))
        self.out_channels = out_channels

    def forward(self, maps: list[Tensor]) -> Tensor:
        return self.conv(torch.cat(maps, dim=1))


class BEVFusion(nn.Module):
    """Camera + LiDAR: CenterPoint's pillar branch and a camera branch fused on the pillar canvas.

    Args:
        pillarizer, encoder: CenterPoint's pillar branch.
        camera: the camera branch, on the pillar canvas grid.
        fuser: concatenated (pillar, camera) canvases -> the backbone's input.
        backbone, neck, head: as CenterPoint's.
        config, camera_config: what the parts were built for (kept for decoding and checkpoints).

    Forward:
        points: (N, 5) float32 x, y, z, intensity, time lag (keyframe LiDAR frame, augmented);
        batch_index: (N,) int64 frame of each point; batch_size: frames B;
        camera: the frames' CameraInputs (B frames, bev_aug the points' augmentation).
        Returns a DetectorOutput with maps of shape (B, ., H, W), `config.head_shape`.
    """

    def __init__(self, pillarizer: Pillarizer, encoder: PillarFeatureNet, camera: CameraBranch, fuser: ConvFuser,
                 backbone: SecondBackbone, neck: SecondFPN, head: CenterHead, config: TrainingConfig,
                 camera_config: CameraConfig) -> None:
        super().__init__()
        self.pillarizer = pillarizer
        self.encoder = encoder
        self.camera = camera
        self.fuser = fuser
        self.backbone = backbone
        self.neck = neck
        self.head = head
        self.config = config
        self.camera_config = camera_config

    def bev_features(self, points: Tensor, batch_index: Tensor, batch_size: int, camera: CameraInputs) -> Tensor:
        """(B, fuser_channels, ny, nx) fused canvas."""
        return self._features_and_depth(points, batch_index, batch_size, camera)[0]

    def _features_and_depth(self, points: Tensor, batch_index: Tensor, batch_size: int,
                            camera: CameraInputs) -> tuple[Tensor, Tensor | None]:
        if camera.batch_size != batch_size:
            raise TrainingDataError(f"camera inputs hold {camera.batch_size} frames, the points {batch_size}")
        pillars = self.pillarizer(points, batch_index, batch_size)
        lidar = scatter_to_bev(self.encoder(pillars), pillars.pillar_keys, batch_size, self.config.grid)
        canvas, depth = self.camera.canvas_and_depth(camera, _supervises_depth(self))
        return self.fuser([lidar, canvas.to(lidar.dtype)]), depth

    def forward(self, points: Tensor, batch_index: Tensor, batch_size: int, camera: CameraInputs) -> DetectorOutput:
        features, depth = self._features_and_depth(points, batch_index, batch_size, camera)
        output = self.head(self.neck(self.backbone(features)))
        output.depth_logits = depth
        return output


class BEVFusionC(nn.Module):
    """Camera only: the camera branch's canvas straight into CenterPoint's backbone, neck and head.

    Forward: CameraInputs -> DetectorOutput with maps of shape (B, ., H, W), `config.head_shape`.
    """

    def __init__(self, camera: CameraBranch, backbone: SecondBackbone, neck: SecondFPN, head: CenterHead,
                 config: TrainingConfig, camera_config: CameraConfig) -> None:
        super().__init__()
        self.camera = camera
        self.backbone = backbone
        self.neck = neck
        self.head = head
        self.config = config
        self.camera_config = camera_config

    def bev_features(self, camera: CameraInputs) -> Tensor:
        """(B, bev_channels, ny, nx) camera canvas."""
        return self.camera(camera)

    def forward(self, camera: CameraInputs) -> DetectorOutput:
        canvas, depth = self.camera.canvas_and_depth(camera, _supervises_depth(self))
        output = self.head(self.neck(self.backbone(canvas)))
        output.depth_logits = depth
        return output


def _supervises_depth(model: nn.Module) -> bool:
    """Whether a camera model in its forward pass hands out its depth logits: in training, with a depth loss weight."""
    return model.training and model.camera_config.depth_loss_weight > 0


def build_camera_branch(config: TrainingConfig, camera_config: CameraConfig) -> CameraBranch:
    """The default camera branch for a pair of configs (weights from the current generator state)."""
    c, momentum = camera_config, config.model.batchnorm_momentum
    backbone = ResNetBackbone(c.backbone_channels, c.backbone_blocks, momentum)
    neck = ImageFPN(tuple(backbone.out_channels[i] for i in c.neck_stages), c.neck_channels, momentum)
    view = LSSViewTransform(c.neck_channels, c.context_channels, c.bev_channels, c.depth_values_m, c.pool_grid(config.grid),
                            c.bev_downsample, momentum)
    return CameraBranch(backbone, neck, view, c.neck_stages)


def check_image_backbone_weights(camera_config: CameraConfig) -> None:
    """Raise CheckpointError (naming the file) unless `camera_config.backbone_weights` is empty or fits its backbone."""
    if camera_config.backbone_weights:
        backbone = ResNetBackbone(camera_config.backbone_channels, camera_config.backbone_blocks, 0.1)
        load_image_backbone_weights(backbone, camera_config.backbone_weights)


def build_bevfusion(config: TrainingConfig, camera_config: CameraConfig, *, seed: int | None = None) -> BEVFusion:
    """The default BEVFusion; with `seed`, weights are reproducible and the global generator is left as it was."""
    return _seeded(seed, lambda: _build_bevfusion(config, camera_config))


def build_bevfusion_c(config: TrainingConfig, camera_config: CameraConfig, *, seed: int | None = None) -> BEVFusionC:
    """The default BEVFusion-C (camera only); `seed` as in `build_bevfusion`."""
    return _seeded(seed, lambda: _build_bevfusion_c(config, camera_config))


def _seeded(seed: int | None, build: Callable[[], M]) -> M:
    """`build()`, under a forked generator seeded with `seed` unless None."""
    if seed is None:
        return build()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return build()


def _build_bevfusion(config: TrainingConfig, camera_config: CameraConfig) -> BEVFusion:
    m = config.model
    encoder = PillarFeatureNet(m.pfn_filters, config.grid, m.batchnorm_momentum)
    camera = build_camera_branch(config, camera_config)
    fuser = ConvFuser(encoder.out_channels + camera.view_transform.out_channels, camera_config.fuser_channels,
                      m.batchnorm_momentum)
    return BEVFusion(Pillarizer(config.grid), encoder, camera, fuser, *build_bev_decoder(config, fuser.out_channels), config,
                     camera_config)


def _build_bevfusion_c(config: TrainingConfig, camera_config: CameraConfig) -> BEVFusionC:
    camera = build_camera_branch(config, camera_config)
    return BEVFusionC(camera, *build_bev_decoder(config, camera.view_transform.out_channels), config, camera_config)


# -- models by kind ---------------------------------------------------------------------------
Detector3D = Union[CenterPoint, BEVFusion, BEVFusionC]


def check_model_kind(kind: str, camera_config: CameraConfig | None) -> None:
    """Raise TrainingConfigError unless `kind` is known and has a camera config exactly when it uses cameras."""
    if kind not in MODEL_KINDS:
        raise TrainingConfigError("model", kind, f"unknown model kind; available: {', '.join(MODEL_KINDS)}")
    if kind in CAMERA_MODELS and camera_config is None:
        raise TrainingConfigError("model", kind, "a camera model needs a camera config (a camera preset)")
    if kind not in CAMERA_MODELS and camera_config is not None:
        raise TrainingConfigError("model", kind, "takes no camera config (it reads only LiDAR)")


def build_model(kind: str, config: TrainingConfig, camera_config: CameraConfig | None = None, *,
                seed: int | None = None) -> Detector3D:
    """The default model of a kind: CenterPoint, BEVFusion or BEVFusion-C (`seed` as in `build_centerpoint`).

    Raises:
        TrainingConfigError: an unknown kind, a camera model without a camera config or
            CenterPoint with one.
    """
    check_model_kind(kind, camera_config)
    if kind == "bevfusion" and camera_config is not None:
        return build_bevfusion(config, camera_config, seed=seed)
    if kind == "bevfusion-c" and camera_config is not None:
        return build_bevfusion_c(config, camera_config, seed=seed)
    return build_centerpoint(config, seed=seed)


def model_kind_of(model: nn.Module) -> str:
    """The kind of a built model ("centerpoint", "bevfusion", "bevfusion-c")."""
    if isinstance(model, BEVFusion):
        return "bevfusion"
    if isinstance(model, BEVFusionC):
        return "bevfusion-c"
    return "centerpoint"


def forward_model(model: nn.Module, kind: str, points: Tensor, batch_index: Tensor, batch_size: int,
                  camera: CameraInputs | None) -> DetectorOutput:
    """Call `model` (of `kind`, possibly wrapped in DistributedDataParallel) with the inputs its kind takes.

    Raises:
        TrainingDataError: a camera model without camera inputs.
    """
    if kind == "centerpoint":
        return model(points, batch_index, batch_size)
    if camera is None:
        raise TrainingDataError(f"a {kind} model needs camera inputs; the batch has none")
    if kind == "bevfusion-c":
        return model(camera)
    return model(points, batch_index, batch_size, camera)
