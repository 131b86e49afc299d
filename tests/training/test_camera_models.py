"""The camera students (BEVFusion, BEVFusion-C): the view transform's geometry against a plain
unprojection loop, bev_pool against a reference scatter, augmentation, missing cameras,
one-batch overfits, output shapes, the camera config and image backbone weights."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
import torch

from cm3d_pipeline.training.camera_config import CameraConfig, camera_preset_names, load_camera_preset
from cm3d_pipeline.training.config import GridConfig, TrainingConfig, TrainingConfigError
from cm3d_pipeline.training.errors import CheckpointError
from cm3d_pipeline.training.fusion import (
    BEVFusion, BEVFusionC, CameraInputs, build_bevfusion, build_bevfusion_c, build_camera_branch,
)
from cm3d_pipeline.training.head import DetectorOutput
from cm3d_pipeline.training.image_backbone import ResNetBackbone, load_image_backbone_weights
from cm3d_pipeline.training.losses import centerpoint_loss, depth_loss
from cm3d_pipeline.training.model import build_centerpoint
from cm3d_pipeline.training.targets import TaskTargets, assign_targets
from cm3d_pipeline.training.view_transform import LSSViewTransform, bev_pool, depth_bin_targets, frustum_points, lift_features
from tests.training._data import tiny

GRID = GridConfig(point_range_m=(-40.0, -40.0, -5.0, 40.0, 40.0, 3.0), pillar_size_m=(1.0, 1.0))
IMAGE = (64, 176)  # (H, W)
FEATURE = (8, 22)  # stride 8
DEPTHS = torch.arange(1.0, 41.0, 2.0, dtype=torch.float64)  # 20 bins
# a small world for the trained models: 64 x 64 pillars of 0.4 m, 32 x 32 head cells
SMALL = {"grid.point_range_m": [-12.8, -12.8, -5.0, 12.8, 12.8, 3.0]}
SMALL_CAMERA = {"image_size": [32, 88], "depth_bins_m": [1.0, 25.0, 1.0], "backbone_channels": [8, 16, 32, 32],
                "neck_channels": 16, "context_channels": 8, "bev_channels": 8, "fuser_channels": 16}


def _T_lidar_from_camera(position: tuple[float, float, float], yaw_rad: float) -> torch.Tensor:
    """(4, 4) a level camera at `position` looking along yaw (OpenCV axes: x right, y down, z forward)."""
    forward = [math.cos(yaw_rad), math.sin(yaw_rad), 0.0]
    right = [math.sin(yaw_rad), -math.cos(yaw_rad), 0.0]
    down = [0.0, 0.0, -1.0]
    T = torch.eye(4, dtype=torch.float64)
    T[:3, 0], T[:3, 1], T[:3, 2] = torch.tensor(right), torch.tensor(down), torch.tensor(forward)
    T[:3, 3] = torch.tensor(position)
    return T


def _K(fx: float, fy: float, cx: float, cy: float) -> torch.Tensor:
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _rotation_z(yaw_rad: float) -> torch.Tensor:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    R = torch.eye(4, dtype=torch.float64)
    R[:2, :2] = torch.tensor([[c, -s], [s, c]])
    return R


def _cell(x: float, y: float, grid: GridConfig) -> tuple[int, int]:
    """(row, col) of a point, as the Pillarizer keys it."""
    r, (sx, sy) = grid.point_range_m, grid.pillar_size_m
    return int(math.floor((y - r[1]) / sy)), int(math.floor((x - r[0]) / sx))


def _reference_lift_splat(weights: np.ndarray, context: np.ndarray, K: np.ndarray, T: np.ndarray,
                          grid: GridConfig) -> np.ndarray:
    """The plain version: per (d, v, u) the pixel at the cell centre, unprojected at depth d and moved to
    the LiDAR frame, its weighted context added to its cell. weights (D, fh, fw), context (C, fh, fw)."""
    (H, W), (fh, fw) = IMAGE, FEATURE
    nx, ny = grid.grid_shape
    r = grid.point_range_m
    canvas = np.zeros((context.shape[0], ny, nx))
    K_inv = np.linalg.inv(K)
    for d, depth in enumerate(DEPTHS.tolist()):
        for v in range(fh):
            for u in range(fw):
                pixel = np.array([(u + 0.5) * W / fw - 0.5, (v + 0.5) * H / fh - 0.5, 1.0])
                x, y, z, _ = T @ np.append(depth * (K_inv @ pixel), 1.0)
                if not (r[0] <= x < r[3] and r[1] <= y < r[4] and r[2] <= z < r[5]):
                    continue
                row, col = _cell(x, y, grid)
                canvas[:, row, col] += weights[d, v, u] * context[:, v, u]
    return canvas


def _lift_splat(depth: torch.Tensor, context: torch.Tensor, K: torch.Tensor, T: torch.Tensor,
                bev_aug: torch.Tensor | None = None, grid: GridConfig = GRID) -> torch.Tensor:
    """One camera through lift_features, frustum_points and bev_pool: (C, ny, nx)."""
    lifted = lift_features(depth[None], context[None])
    points = frustum_points(K[None], T[None], IMAGE, FEATURE, DEPTHS, None if bev_aug is None else bev_aug[None])
    return bev_pool(lifted, points, torch.zeros(lifted.shape[:4], dtype=torch.long), 1, grid)[0]


def test_a_one_hot_depth_lands_in_the_cell_the_unprojection_loop_computes() -> None:
    D, (fh, fw), C = len(DEPTHS), FEATURE, 3
    # cell (v=3, u=10) has its centre pixel (83.5, 27.5) at the principal point: its ray is the optical axis
    K = _K(60.0, 60.0, 83.5, 27.5)
    T = _T_lidar_from_camera((1.5, 0.3, 1.6), 0.0)
    context = torch.rand(C, fh, fw, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) + 0.5
    depth = torch.zeros(D, fh, fw, dtype=torch.float64)
    depth[7, 3, 10] = 1.0  # 15 m straight ahead of a camera looking along +x
    canvas = _lift_splat(depth, context, K, T)
    nonzero = torch.nonzero(canvas.abs().sum(0))
    assert nonzero.tolist() == [list(_cell(1.5 + 15.0, 0.3, GRID))]
    row, col = nonzero[0].tolist()
    assert torch.allclose(canvas[:, row, col], context[:, 3, 10])
    expected = _reference_lift_splat(depth.numpy(), context.numpy(), K.numpy(), T.numpy(), GRID)
    np.testing.assert_allclose(canvas.numpy(), expected, atol=1e-12)

    # a cell right of the image centre lands right of the camera: smaller y, a lower row
    depth.zero_()
    depth[7, 3, 18] = 1.0
    (row_right, _), = torch.nonzero(_lift_splat(depth, context, K, T).abs().sum(0)).tolist()
    assert row_right < row


def test_lift_splat_matches_the_loop_for_a_yawed_camera_and_a_depth_per_cell() -> None:
    rng = torch.Generator().manual_seed(1)
    D, (fh, fw), C = len(DEPTHS), FEATURE, 2
    K = _K(70.0, 68.0, 90.0, 30.0)
    T = _T_lidar_from_camera((0.5, -0.8, 1.5), math.radians(-125.0))
    bins = torch.randint(0, D, (fh, fw), generator=rng)
    depth = torch.nn.functional.one_hot(bins, D).permute(2, 0, 1).double()
    context = torch.randn(C, fh, fw, dtype=torch.float64, generator=rng)
    canvas = _lift_splat(depth, context, K, T)
    expected = _reference_lift_splat(depth.numpy(), context.numpy(), K.numpy(), T.numpy(), GRID)
    assert (np.abs(expected).sum(0) > 0).sum() > 50  # most cells of the frustum land inside the grid
    np.testing.assert_allclose(canvas.numpy(), expected, atol=1e-12)


def _reference_pool(features: torch.Tensor, points: torch.Tensor, frame: torch.Tensor, batch_size: int,
                    grid: GridConfig) -> torch.Tensor:
    """The plain version: index_add_ of every in-range point's feature at its cell."""
    r, (sx, sy) = grid.point_range_m, grid.pillar_size_m
    nx, ny = grid.grid_shape
    x, y, z = points.unbind(1)
    inside = (x >= r[0]) & (x < r[3]) & (y >= r[1]) & (y < r[4]) & (z >= r[2]) & (z < r[5])
    col = ((x[inside] - r[0]) / sx).floor().long()
    row = ((y[inside] - r[1]) / sy).floor().long()
    key = frame[inside] * ny * nx + row * nx + col
    canvas = torch.zeros(batch_size * ny * nx, features.shape[1], dtype=features.dtype).index_add_(0, key, features[inside])
    return canvas.view(batch_size, ny, nx, -1).permute(0, 3, 1, 2)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_bev_pool_equals_a_reference_scatter_and_its_gradient(dtype: torch.dtype) -> None:
    rng = torch.Generator().manual_seed(2)
    grid = GridConfig(point_range_m=(-4.0, -3.0, -1.0, 4.0, 3.0, 1.0), pillar_size_m=(0.5, 0.5))
    n, C, B = 3000, 5, 3
    points = torch.rand(n, 3, generator=rng, dtype=torch.float64) * torch.tensor([10.0, 8.0, 2.6]) - torch.tensor([5.0, 4.0, 1.3])
    points[:4] = torch.tensor([[-4.0, -3.0, -1.0], [4.0, 0.0, 0.0], [0.0, 3.0, 0.0], [0.0, 0.0, 1.0]])  # min in, max out
    points = points.to(dtype)
    frame = torch.randint(0, B, (n,), generator=rng)
    features = torch.randn(n, C, generator=rng, dtype=dtype, requires_grad=True)
    reference_features = features.detach().clone().requires_grad_(True)
    upstream = torch.randn(B, C, *reversed(grid.grid_shape), generator=rng, dtype=dtype)

    pooled = bev_pool(features, points, frame, B, grid)
    expected = _reference_pool(reference_features, points, frame, B, grid)
    assert 0 < int((expected.abs().sum(1) > 0).sum()) < B * 16 * 12
    tol = 1e-12 if dtype == torch.float64 else 1e-4
    torch.testing.assert_close(pooled, expected, atol=tol, rtol=tol)
    (pooled * upstream).sum().backward()
    (expected * upstream).sum().backward()
    torch.testing.assert_close(features.grad, reference_features.grad, atol=tol, rtol=tol)
    assert float(features.grad[1:4].abs().sum()) == 0.0  # the points on the max faces are out

    # the (N, D, fh, fw, C) layout pools the same as the flat one; no point in range gives zeros
    shaped = bev_pool(features.detach().view(2, 3, 10, 50, C), points.view(2, 3, 10, 50, 3), frame.view(2, 3, 10, 50), B, grid)
    torch.testing.assert_close(shaped, pooled.detach())
    assert bev_pool(features[:0], points[:0], frame[:0], B, grid).abs().sum() == 0


def test_bev_aug_moves_the_pooled_feature_to_the_rotated_cell() -> None:
    D, (fh, fw) = len(DEPTHS), FEATURE
    K = _K(60.0, 60.0, 83.5, 27.5)
    T = _T_lidar_from_camera((1.5, 0.3, 1.6), math.radians(20.0))
    context = torch.ones(1, fh, fw, dtype=torch.float64)
    depth = torch.zeros(D, fh, fw, dtype=torch.float64)
    depth[9, 3, 10] = 1.0  # 19 m along the optical axis
    point = T[:3, 3] + 19.0 * T[:3, 2]
    for yaw in (math.radians(70.0), math.radians(-150.0)):
        rotated = _rotation_z(yaw)[:3, :3] @ point
        canvas = _lift_splat(depth, context, K, T, bev_aug=_rotation_z(yaw))
        assert torch.nonzero(canvas[0]).tolist() == [list(_cell(float(rotated[0]), float(rotated[1]), GRID))]
        assert _cell(float(rotated[0]), float(rotated[1]), GRID) != _cell(float(point[0]), float(point[1]), GRID)


def _two_cameras(batch: int, dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 2, 3, 3) intrinsics and (B, 2, 4, 4) extrinsics of a front and a back-left camera at IMAGE size."""
    K = torch.stack([_K(60.0, 60.0, 88.0, 32.0), _K(45.0, 45.0, 86.0, 30.0)])
    T = torch.stack([_T_lidar_from_camera((1.5, 0.0, 1.6), 0.0), _T_lidar_from_camera((0.5, 0.8, 1.6), math.radians(120.0))])
    return K.expand(batch, 2, 3, 3).to(dtype), T.expand(batch, 2, 4, 4).to(dtype)


def test_rotating_the_world_by_90_degrees_rotates_the_camera_canvas() -> None:
    # float64: no point sits within rounding of a cell boundary, so the rotated canvas is exact
    view = LSSViewTransform(16, 4, 4, tuple(DEPTHS.tolist()), GRID).double().eval()
    features = torch.randn(1, 2, 16, *FEATURE, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    K, T = _two_cameras(1, torch.float64)
    with torch.no_grad():
        plain = view(features, K, T, IMAGE)
        turned = view(features, K, T, IMAGE, bev_aug=_rotation_z(math.pi / 2)[None])
    # (x, y) -> (-y, x): the new cell (row, col) holds the old cell (nx - 1 - col, row)
    expected = plain.flip(-2).transpose(-2, -1)
    assert float(plain.abs().sum()) > 0
    torch.testing.assert_close(turned, expected, atol=1e-9, rtol=1e-9)


def _small_configs() -> tuple[TrainingConfig, CameraConfig]:
    return tiny(**SMALL), load_camera_preset("tiny").with_overrides(**SMALL_CAMERA)


def _camera_inputs(batch: int, generator: torch.Generator, mask: torch.Tensor | None = None) -> CameraInputs:
    """Four level cameras (front, left, back, right) with a 90 degree field of view, random 32 x 88 images."""
    H, W = 32, 88
    K = _K(W / 2, W / 2, W / 2 - 0.5, H / 2 - 0.5).float()
    T = torch.stack([_T_lidar_from_camera((0.0, 0.0, 1.6), k * math.pi / 2) for k in range(4)]).float()
    return CameraInputs(images=torch.randn(batch, 4, 3, H, W, generator=generator),
                        intrinsics=K.expand(batch, 4, 3, 3).clone(), T_lidar_from_camera=T.expand(batch, 4, 4, 4).clone(),
                        bev_aug=torch.eye(4).expand(batch, 4, 4).clone(),
                        camera_mask=torch.ones(batch, 4, dtype=torch.bool) if mask is None else mask)


def test_a_missing_camera_contributes_nothing_and_all_missing_gives_zeros() -> None:
    config, camera_config = _small_configs()
    branch = build_camera_branch(config, camera_config.with_overrides(bev_downsample=2)).train()
    g = torch.Generator().manual_seed(4)
    cams = _camera_inputs(1, g, mask=torch.tensor([[True, False, True, False]]))
    cams.images[0, 1] = float("nan")  # a missing camera's image is never read
    only_present = CameraInputs(cams.images[:, ::2], cams.intrinsics[:, ::2], cams.T_lidar_from_camera[:, ::2], cams.bev_aug,
                                cams.camera_mask[:, ::2])
    out = branch(cams)
    alone = branch(only_present)
    assert torch.isfinite(out).all() and float(out.detach().abs().sum()) > 0
    torch.testing.assert_close(out, alone)
    out.sum().backward()  # the graph through the present cameras only
    assert all(torch.isfinite(p.grad).all() for p in branch.parameters() if p.grad is not None)

    none = branch(_camera_inputs(2, g, mask=torch.zeros(2, 4, dtype=torch.bool)))
    assert none.shape == (2, camera_config.bev_channels, *reversed(config.grid.grid_shape))
    assert float(none.abs().sum()) == 0.0
    # in a batch, a frame without cameras gets zeros (after the downsample block too); the other is unchanged
    branch.eval()
    mixed = _camera_inputs(2, g, mask=torch.tensor([[True, True, False, True], [False] * 4]))
    with torch.no_grad():
        both = branch(mixed)
        first = branch(CameraInputs(mixed.images[:1], mixed.intrinsics[:1], mixed.T_lidar_from_camera[:1], mixed.bev_aug[:1],
                                    mixed.camera_mask[:1]))
    assert float(both[1].abs().sum()) == 0.0
    torch.testing.assert_close(both[:1], first)


def _lidar_batch(boxes: list[torch.Tensor], generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Ground points plus 80 points inside each box per frame: (N, 5) points and (N,) frames."""
    points, frames = [], []
    for b, frame_boxes in enumerate(boxes):
        ground = torch.rand(400, 3, generator=generator) * torch.tensor([25.0, 25.0, 0.1]) - torch.tensor([12.5, 12.5, 1.8])
        parts = [ground]
        for box in frame_boxes:
            local = (torch.rand(80, 3, generator=generator) - 0.5) * box[3:6]
            c, s = math.cos(float(box[6])), math.sin(float(box[6]))
            xy = local[:, :2] @ torch.tensor([[c, s], [-s, c]])
            parts.append(torch.cat([xy + box[:2], local[:, 2:] + box[2]], dim=1))
        xyz = torch.cat(parts)
        points.append(torch.cat([xyz, torch.rand(len(xyz), 1, generator=generator), torch.zeros(len(xyz), 1)], dim=1))
        frames.append(torch.full((len(xyz),), b, dtype=torch.long))
    return torch.cat(points), torch.cat(frames)


def _overfit(model: torch.nn.Module, forward: Callable[[torch.Tensor, torch.Tensor, CameraInputs], DetectorOutput],
             config: TrainingConfig, steps: int) -> tuple[list[float], DetectorOutput, list[TaskTargets]]:
    """Train on one batch as trainer.py does; the losses, the last output and the targets."""
    # a car ahead-left and a pedestrian behind-right in frame 0, a car to the right in frame 1
    boxes = [torch.tensor([[6.0, 2.0, -0.8, 4.5, 1.9, 1.6, 0.3, 0.0, 0.0], [-4.0, -5.0, -0.9, 0.7, 0.7, 1.8, 0.0, 0.0, 0.0]]),
             torch.tensor([[1.0, -7.0, -0.8, 4.2, 1.8, 1.5, -1.2, 0.0, 0.0]])]
    labels = [torch.tensor([config.classes.index("car"), config.classes.index("pedestrian")]),
              torch.tensor([config.classes.index("car")])]
    per_frame = [assign_targets(b, lab, config) for b, lab in zip(boxes, labels)]
    targets = [TaskTargets.stack([f[t] for f in per_frame]) for t in range(len(per_frame[0]))]
    g = torch.Generator().manual_seed(5)
    points, frames = _lidar_batch(boxes, g)
    cams = _camera_inputs(2, g)
    opt = torch.optim.AdamW(model.parameters(), 3e-3, weight_decay=0.0)
    losses = []
    model.train()
    for _ in range(steps):
        output = forward(points, frames, cams)
        terms = centerpoint_loss(output, targets, config.loss)
        terms["loss"].backward()
        opt.step()
        opt.zero_grad()
        losses.append(float(terms["loss"].detach()))
    return losses, output, targets


@pytest.mark.parametrize("kind", ["bevfusion", "bevfusion_c"])
def test_one_batch_overfit(kind: str) -> None:
    config, camera_config = _small_configs()
    model: BEVFusion | BEVFusionC
    if kind == "bevfusion":
        model = build_bevfusion(config, camera_config, seed=0)
        forward = lambda p, f, c: model(p, f, 2, c)  # noqa: E731
    else:
        model = build_bevfusion_c(config, camera_config, seed=0)
        forward = lambda p, f, c: model(c)  # noqa: E731
    stem = model.camera.backbone.stem[0][0].weight
    stem_before = stem.detach().clone()
    losses, output, targets = _overfit(model, forward, config, steps=40)
    # measured: 57 -> 1.7 (BEVFusion), 64 -> 1.9 (BEVFusion-C); with every camera masked BEVFusion-C stays above 21
    assert losses[-1] < 0.15 * losses[0], losses
    # every object's centre cell is the peak of its frame's heatmap channel
    for task, target in zip(output.tasks, targets):
        for b, k in torch.nonzero(target.mask).tolist():
            cell = int(target.index[b, k])
            channel = int(torch.nonzero(target.heatmap[b].flatten(1)[:, cell] == 1)[0])
            assert int(task.heatmap[b, channel].flatten().argmax()) == cell
    assert not torch.equal(stem.detach(), stem_before)  # the gradient reaches the image backbone through bev_pool


def test_output_maps_have_centerpoint_shapes_for_the_tiny_preset() -> None:
    config, camera_config = TrainingConfig.preset_config("tiny"), load_camera_preset("tiny")
    g = torch.Generator().manual_seed(6)
    K, T = _two_cameras(1)
    cams = CameraInputs(torch.randn(1, 2, 3, *camera_config.image_size, generator=g), K, T, torch.eye(4)[None],
                        torch.ones(1, 2, dtype=torch.bool))
    points = torch.cat([torch.rand(3000, 3, generator=g) * 60 - 30, torch.rand(3000, 2, generator=g)], dim=1)
    frames = torch.zeros(3000, dtype=torch.long)
    with torch.no_grad():
        reference = build_centerpoint(config, seed=0).eval()(points, frames, 1)
        fused = build_bevfusion(config, camera_config, seed=0).eval()(points, frames, 1, cams)
        camera_only = build_bevfusion_c(config, camera_config, seed=0).eval()(cams)
    for out in (fused, camera_only):
        assert len(out.tasks) == len(reference.tasks)
        for task, ref in zip(out.tasks, reference.tasks):
            assert task.heatmap.shape == ref.heatmap.shape == (1, ref.heatmap.shape[1], *config.head_shape)
            assert task.box.shape == ref.box.shape
            assert torch.isfinite(task.heatmap).all() and torch.isfinite(task.box).all()


def test_camera_config_errors_name_the_field() -> None:
    cases = {"camera.neck_stride": {"neck_stride": 32}, "camera.image_size": {"image_size": (250, 704)},
             "camera.depth_bins_m": {"depth_bins_m": (5.0, 1.0, 0.5)}, "camera.context_channels": {"context_channels": 0},
             "camera.backbone_channels/backbone_blocks": {"backbone_blocks": (2, 2, 2)},
             "camera.bev_downsample": {"bev_downsample": 0}}
    for name, fields in cases.items():
        with pytest.raises(TrainingConfigError, match=name) as info:
            CameraConfig(**fields)
        assert info.value.field_name == name
    with pytest.raises(TrainingConfigError, match="neck_chanels"):
        CameraConfig.from_dict({"neck_chanels": 3})
    with pytest.raises(TrainingConfigError, match="image_size"):
        CameraConfig.from_dict({"image_size": [256]})


def test_camera_presets_load_and_round_trip() -> None:
    assert {"nuscenes", "tiny"} <= set(camera_preset_names())
    for name in camera_preset_names():
        preset = load_camera_preset(name)
        assert preset.preset == name
        assert CameraConfig.from_dict(json.loads(preset.to_json())) == preset
    nuscenes = load_camera_preset("nuscenes")
    # the file restates the defaults, and turns on BEVFusion's rotation (off by default for older checkpoints)
    assert nuscenes == CameraConfig(augment_rotate_deg=(-5.4, 5.4))
    assert (nuscenes.image_size, nuscenes.feature_size, nuscenes.num_depth_bins) == ((256, 704), (32, 88), 118)
    assert (nuscenes.context_channels, nuscenes.bev_channels, nuscenes.fuser_channels) == (80, 80, 256)
    assert load_camera_preset("tiny").feature_size == (8, 22)
    with pytest.raises(TrainingConfigError, match="unknown preset"):
        load_camera_preset("huge")


def test_image_backbone_weights_round_trip_and_a_wrong_file_names_file_and_key(tmp_path: Path) -> None:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        source = ResNetBackbone((8, 16, 32), (1, 2, 1)).eval()
        torch.manual_seed(1)
        target = ResNetBackbone((8, 16, 32), (1, 2, 1)).eval()
    path = tmp_path / "backbone.pt"
    torch.save(source.state_dict(), path)
    load_image_backbone_weights(target, path)
    images = torch.randn(2, 3, 32, 64, generator=torch.Generator().manual_seed(7))
    for a, b in zip(source(images), target(images)):
        assert torch.equal(a, b)

    state = source.state_dict()
    missing = dict(state)
    del missing["stages.1.1.conv2.0.weight"]
    torch.save(missing, tmp_path / "missing.pt")
    torch.save({**state, "fc.weight": torch.zeros(3)}, tmp_path / "extra.pt")
    torch.save(ResNetBackbone((8, 16, 64), (1, 2, 1)).state_dict(), tmp_path / "wider.pt")
    (tmp_path / "garbage.pt").write_bytes(b"not a torch file")
    expectations = {"missing.pt": "missing key 'stages.1.1.conv2.0.weight'", "extra.pt": "unexpected key 'fc.weight'",
                    "wider.pt": "key 'stages.2.0.conv1.0.weight' has shape (64, 16, 3, 3)",
                    "garbage.pt": "not a readable torch file", "absent.pt": "no such file"}
    for name, problem in expectations.items():
        with pytest.raises(CheckpointError) as info:
            load_image_backbone_weights(target, tmp_path / name)
        message = str(info.value)
        assert str(tmp_path / name) in message and problem in message, message
        assert "\n" not in message


def test_depth_targets_give_each_cell_the_bin_of_its_nearest_point() -> None:
    """A level camera looking along +x with cell (v=3, u=10) on its optical axis (as above): a point
    15 m ahead on the axis and one 22 m ahead behind it mark that cell with 15 m's bin; a point in
    another cell marks that one; points behind the camera or past the last bin mark nothing. The
    LiDAR-frame augmentation moves the points and the camera alike, so the labels do not change."""
    K = _K(60.0, 60.0, 83.5, 27.5)
    T = _T_lidar_from_camera((1.5, 0.3, 1.6), 0.0)
    points = torch.tensor([[16.5, 0.3, 1.6], [23.5, 0.3, 1.6],    # on the axis: 15 m and, hidden behind it, 22 m
                           [6.5, 0.3 - 5.0 * 24 / 60, 1.6],       # 5 m ahead, 24 px (3 cells) right of the centre: cell u = 13
                           [-8.0, 0.3, 1.6], [60.0, 0.3, 1.6]],   # behind the camera; 58.5 m, past the last bin
                          dtype=torch.float64)
    depths = DEPTHS
    step = float(depths[1] - depths[0])
    args = (K[None, None], T[None, None], torch.eye(4, dtype=torch.float64)[None], torch.ones(1, 1, dtype=torch.bool),
            IMAGE, FEATURE, depths)
    bins = depth_bin_targets(points, torch.zeros(len(points), dtype=torch.long), *args)
    assert bins.shape == (1, *FEATURE)
    expected = torch.full(FEATURE, -1, dtype=torch.long)
    expected[3, 10] = round((15.0 - float(DEPTHS[0])) / step)
    expected[3, 13] = round((5.0 - float(DEPTHS[0])) / step)
    assert torch.equal(bins[0], expected), torch.nonzero(bins[0] >= 0).tolist()
    # rotate the world (points and camera) by the same augmentation: the same labels
    aug = _rotation_z(0.7)
    moved = points @ aug[:3, :3].T
    rotated = depth_bin_targets(moved, torch.zeros(len(points), dtype=torch.long), K[None, None], T[None, None], aug[None],
                                torch.ones(1, 1, dtype=torch.bool), IMAGE, FEATURE, depths)
    assert torch.equal(rotated, bins)
    # a point of another frame is not this frame's
    other = depth_bin_targets(points, torch.ones(len(points), dtype=torch.long), *args)
    assert bool((other < 0).all())


def test_depth_supervision_adds_a_term_that_training_drives_down() -> None:
    """With camera.depth_loss_weight > 0 a training forward pass hands out the depth logits, the
    trainer's depth term is finite and falls over a few steps on one batch; in eval mode, or
    with the weight 0, no logits come out (prediction and the default runs are unchanged)."""
    config, camera_config = _small_configs()
    supervised = camera_config.with_overrides(depth_loss_weight=1.0)
    model = build_bevfusion_c(config, supervised, seed=0).train()
    g = torch.Generator().manual_seed(7)
    cams = _camera_inputs(2, g)
    points, frames = _lidar_batch([torch.tensor([[6.0, 2.0, -0.8, 4.5, 1.9, 1.6, 0.3, 0.0, 0.0]]),
                                   torch.tensor([[1.0, -7.0, -0.8, 4.2, 1.8, 1.5, -1.2, 0.0, 0.0]])], g)
    bins = depth_bin_targets(points, frames, cams.intrinsics, cams.T_lidar_from_camera, cams.bev_aug, cams.camera_mask,
                             cams.image_size, supervised.feature_size, model.camera.view_transform.depths_m)
    assert int((bins >= 0).sum()) > 20
    opt = torch.optim.AdamW(model.parameters(), 3e-3, weight_decay=0.0)
    losses = []
    for _ in range(15):
        out = model(cams)
        assert out.depth_logits is not None and out.depth_logits.shape == (8, len(supervised.depth_values_m), *supervised.feature_size)
        loss = depth_loss(out.depth_logits, bins)
        loss.backward()
        opt.step()
        opt.zero_grad()
        losses.append(float(loss.detach()))
    assert math.isfinite(losses[0]) and losses[-1] < 0.5 * losses[0], losses
    assert model.eval()(cams).depth_logits is None
    assert build_bevfusion_c(config, camera_config, seed=0).train()(cams).depth_logits is None
    with pytest.raises(TrainingConfigError, match="camera.depth_loss_weight"):
        camera_config.with_overrides(depth_loss_weight=-1.0)
