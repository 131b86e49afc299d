"""Lift-Splat-Shoot: camera features lifted along depth bins and sum-pooled onto the BEV grid.

Per camera and image-feature cell the depth net predicts a distribution over D depth bins and C
context channels; their outer product (D x C per cell) is placed at the 3D point of every
(camera, depth bin, v, u) (`frustum_points`) and sum-pooled into the (B, C, ny, nx) canvas of a
`GridConfig` with z collapsed (`bev_pool`), the way BEVFusion's `bev_pool` does it: a linear
cell index per point, points outside the range dropped, a sort by index, a cumulative sum over
the features and differences at the run boundaries (LSS's "cumsum trick"), the run sums
scattered to their cells. Plain torch, differentiable w.r.t. the features.

Frames: the camera frame is OpenCV's (x right, y down, z forward); points come out in the
keyframe LiDAR frame (x forward, y left, z up) after `T_lidar_from_camera` and then the
LiDAR-frame augmentation `bev_aug` (the same matrix the points and boxes went through, so the
camera and LiDAR branches see one world). Canvas cells follow `pillars.scatter_to_bev`:
row floor((y - y_min) / size_y), column floor((x - x_min) / size_x).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from cm3d_pipeline.training.config import GridConfig


def fold_image_augmentation(intrinsics: Tensor, image_aug: Tensor) -> Tensor:
    """(..., 3, 3) intrinsics of the augmented image: `image_aug @ intrinsics`.

    `image_aug` maps original pixel coordinates (u, v, 1) to augmented ones (resize, crop, flip,
    rotation as one 3x3 homogeneous matrix with last row (0, 0, 1)); `frustum_points` takes the
    result as its K, so no separate augmentation argument exists.
    """
    return image_aug @ intrinsics


def frustum_points(intrinsics: Tensor, T_lidar_from_camera: Tensor, image_size: tuple[int, int],
                   feature_size: tuple[int, int], depths_m: Tensor, bev_aug: Tensor | None = None) -> Tensor:
    """The LiDAR-frame 3D point of every (camera, depth bin, v, u) feature cell.

    Feature cell (v, u) of an (fh, fw) map of an (H, W) image stands for the pixel at the centre
    of its block, u_px = (u + 0.5) * W / fw - 0.5, v_px = (v + 0.5) * H / fh - 0.5 (integer
    pixel coordinates at pixel centres, OpenCV's convention); at depth d (along the optical
    axis, camera z) its point is d * K^-1 (u_px, v_px, 1) in the camera frame, then
    bev_aug @ T_lidar_from_camera.

    Args:
        intrinsics: (N, 3, 3) K of the augmented image (`fold_image_augmentation`).
        T_lidar_from_camera: (N, 4, 4) camera (OpenCV axes) to keyframe LiDAR frame.
        image_size: (H, W) pixels of the network input.
        feature_size: (fh, fw) cells of the feature map.
        depths_m: (D,) depth of each bin.
        bev_aug: (N, 4, 4) LiDAR-frame augmentation applied after T_lidar_from_camera; None = identity.

    Returns:
        (N, D, fh, fw, 3) float x, y, z metres.
    """
    (H, W), (fh, fw) = image_size, feature_size
    dtype, device = intrinsics.dtype, intrinsics.device
    u = (torch.arange(fw, dtype=dtype, device=device) + 0.5) * (W / fw) - 0.5
    v = (torch.arange(fh, dtype=dtype, device=device) + 0.5) * (H / fh) - 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    pixels = torch.stack([uu, vv, torch.ones_like(uu)], dim=-1)  # (fh, fw, 3)
    transform = T_lidar_from_camera.to(dtype) if bev_aug is None else bev_aug.to(dtype) @ T_lidar_from_camera.to(dtype)
    # x_lidar = R (d K^-1 p) + t = d (R K^-1 p) + t: one 3x3 per camera, then a scale per depth
    ray_to_lidar = transform[:, :3, :3] @ torch.linalg.inv(intrinsics)  # (N, 3, 3)
    directions = torch.einsum("nij,hwj->nhwi", ray_to_lidar, pixels)  # (N, fh, fw, 3)
    depths = depths_m.to(dtype=dtype, device=device)
    return directions[:, None] * depths[None, :, None, None, None] + transform[:, None, None, None, :3, 3]


def lift_features(depth_probs: Tensor, context: Tensor) -> Tensor:
    """(N, D, fh, fw, C) outer product of a depth distribution (N, D, fh, fw) and context (N, C, fh, fw)."""
    return depth_probs[..., None] * context.permute(0, 2, 3, 1)[:, None]


class _RunSums(torch.autograd.Function):
    """Sums of consecutive runs of equal keys by the cumsum trick; gradient: each run's to its points."""

    @staticmethod
    def forward(ctx: Any, features: Tensor, run_id: Tensor, run_end: Tensor) -> Tensor:
        # fp16 / bf16 features (autocast) accumulate in float32; float64 stays float64
        acc = features.to(torch.promote_types(features.dtype, torch.float32))
        ends = torch.cumsum(acc, dim=0)[run_end]
        ctx.save_for_backward(run_id)
        ctx.in_dtype = features.dtype
        return torch.cat([ends[:1], ends[1:] - ends[:-1]], dim=0)

    @staticmethod
    def backward(ctx: Any, grad_runs: Tensor) -> tuple[Tensor, None, None]:
        (run_id,) = ctx.saved_tensors
        return grad_runs[run_id].to(ctx.in_dtype), None, None


def bev_pool(features: Tensor, points: Tensor, batch_index: Tensor, batch_size: int, grid: GridConfig) -> Tensor:
    """Sum-pool point features into the (B, C, ny, nx) canvas of `grid`, z collapsed.

    Points outside `grid.point_range_m` (x, y and z, min inclusive, max exclusive, as the
    Pillarizer) are dropped. The float32 running sum rounds each cell's sum by about
    eps x |the features summed before it|; pass float64 features where that matters. Memory:
    the kept features are gathered once in cell order and summed once (two (M, C) copies; for
    nuScenes sizes, 6 x 118 x 32 x 88 points x 80 channels, about 0.64 GB each per frame).

    Args:
        features: (..., C) float, e.g. (N_cam, D, fh, fw, C) lifted features.
        points: (..., 3) float x, y, z metres of each feature (same leading shape).
        batch_index: (...) int64 frame of each feature (same leading shape), in [0, batch_size).
        batch_size: frames B.
        grid: the BEV grid (range and cell size).

    Returns:
        (B, C, ny, nx), at least float32; cells without points are 0.
    """
    C = features.shape[-1]
    feats = features.reshape(-1, C)
    pts = points.reshape(-1, 3)
    frame = batch_index.reshape(-1).long()
    nx, ny = grid.grid_shape
    r = grid.point_range_m
    size_x, size_y = grid.pillar_size_m
    x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
    inside = (x >= r[0]) & (x < r[3]) & (y >= r[1]) & (y < r[4]) & (z >= r[2]) & (z < r[5])
    kept = torch.nonzero(inside).squeeze(1)
    ix = ((x[kept] - r[0]) / size_x).floor().long().clamp_(0, nx - 1)
    iy = ((y[kept] - r[1]) / size_y).floor().long().clamp_(0, ny - 1)
    keys, order = torch.sort(frame[kept] * (ny * nx) + iy * nx + ix)
    run_end = torch.ones_like(keys, dtype=torch.bool)
    run_end[:-1] = keys[1:] != keys[:-1]
    run_id = torch.cumsum(run_end.long(), dim=0) - run_end.long()  # runs that ended before each point
    sums = _RunSums.apply(feats[kept[order]], run_id, run_end)
    canvas = sums.new_zeros(batch_size * ny * nx, C)
    canvas = canvas.index_put((keys[run_end],), sums)
    return canvas.view(batch_size, ny, nx, C).permute(0, 3, 1, 2).contiguous()


def _conv_bn_relu(in_ch: int, out_ch: int, kernel: int, stride: int, momentum: float) -> list[nn.Module]:
    return [nn.Conv2d(in_ch, out_ch, kernel, stride=stride, padding=kernel // 2, bias=False),
            nn.BatchNorm2d(out_ch, momentum=momentum), nn.ReLU(inplace=True)]


class LSSViewTransform(nn.Module):
    """Image features of every camera -> one BEV canvas per frame (Lift-Splat-Shoot).

    Args:
        in_channels: channels of the image feature map (the neck's).
        context_channels: C, channels lifted per depth bin.
        out_channels: channels of the output canvas.
        depths_m: depth of each of the D bins.
        pool_grid: the grid the lifted features are pooled on.
        downsample: the output is the pooled canvas brought down by this stride (BEVFusion's
            three-conv block: 3x3, 3x3 at the stride, 3x3, each BN + ReLU); with 1 and
            out_channels == C the output is the pooled canvas itself, with 1 otherwise a 1x1 conv.
        bn_momentum: BatchNorm running-statistics momentum.

    Forward: see `forward`. A frame with no valid camera gets an all-zero canvas.
    """

    def __init__(self, in_channels: int, context_channels: int, out_channels: int, depths_m: tuple[float, ...],
                 pool_grid: GridConfig, downsample: int = 1, bn_momentum: float = 0.1) -> None:
        super().__init__()
        self.num_depth_bins = len(depths_m)
        self.context_channels = context_channels
        self.out_channels = out_channels
        self.pool_grid = pool_grid
        self.downsample_factor = downsample
        self.register_buffer("depths_m", torch.tensor(depths_m, dtype=torch.float32), persistent=False)
        self.depth_net = nn.Sequential(*_conv_bn_relu(in_channels, in_channels, 3, 1, bn_momentum),
                                       nn.Conv2d(in_channels, self.num_depth_bins + context_channels, 1))
        self.downsample: nn.Module = nn.Identity()
        if downsample > 1:
            self.downsample = nn.Sequential(*_conv_bn_relu(context_channels, out_channels, 3, 1, bn_momentum),
                                            *_conv_bn_relu(out_channels, out_channels, 3, downsample, bn_momentum),
                                            *_conv_bn_relu(out_channels, out_channels, 3, 1, bn_momentum))
        elif out_channels != context_channels:
            self.downsample = nn.Sequential(*_conv_bn_relu(context_channels, out_channels, 1, 1, bn_momentum))

    @property
    def out_grid_shape(self) -> tuple[int, int]:
        """(nx, ny) of the output canvas."""
        nx, ny = self.pool_grid.grid_shape
        return (nx // self.downsample_factor, ny // self.downsample_factor)

    def forward(self, features: Tensor, intrinsics: Tensor, T_lidar_from_camera: Tensor, image_size: tuple[int, int],
                bev_aug: Tensor | None = None, camera_mask: Tensor | None = None,
                return_depth: bool = False) -> Tensor | tuple[Tensor, Tensor | None]:
        """BEV canvas of the cameras of each frame (and, with return_depth, the depth logits).

        Args:
            features: (B, Ncam, C_in, fh, fw) image features.
            intrinsics: (B, Ncam, 3, 3) K of the augmented images.
            T_lidar_from_camera: (B, Ncam, 4, 4).
            image_size: (H, W) pixels of the images the features come from.
            bev_aug: (B, 4, 4) LiDAR-frame augmentation of each frame; None = identity.
            camera_mask: (B, Ncam) bool, False for a missing camera (its features are never
                read: they may hold anything); None = all present.

        Returns:
            (B, out_channels, ny, nx) on `pool_grid` divided by `downsample`; with return_depth
            also the (Nv, D, fh, fw) depth logits of the present cameras in (frame, camera) order
            (None when no camera is present).
        """
        B, N = features.shape[:2]
        mask = features.new_ones(B, N, dtype=torch.bool) if camera_mask is None else camera_mask.to(torch.bool)
        nx, ny = self.out_grid_shape
        if not bool(mask.any()):
            # nothing to lift; the depth net's BatchNorm must not see an empty batch
            empty = features.new_zeros(B, self.out_channels, ny, nx)
            return (empty, None) if return_depth else empty
        valid = mask.reshape(-1)
        x = features.flatten(0, 1)[valid]
        frame = torch.arange(B, device=features.device).repeat_interleave(N)[valid]
        aug = None if bev_aug is None else bev_aug[:, None].expand(B, N, 4, 4).flatten(0, 1)[valid]
        logits = self.depth_net(x)
        depth = logits[:, : self.num_depth_bins].softmax(dim=1)
        lifted = lift_features(depth, logits[:, self.num_depth_bins:])  # (Nv, D, fh, fw, C)
        dtype = torch.promote_types(lifted.dtype, torch.float32)  # geometry in float32, or float64 for a double model
        points = frustum_points(intrinsics.flatten(0, 1)[valid].to(dtype), T_lidar_from_camera.flatten(0, 1)[valid].to(dtype),
                                image_size, tuple(x.shape[-2:]), self.depths_m, None if aug is None else aug.to(dtype))
        canvas = bev_pool(lifted, points, frame[:, None, None, None].expand(lifted.shape[:4]), B, self.pool_grid)
        canvas = self.downsample(canvas)
        # a frame without cameras sees nothing, also after the downsample block's BN biases
        canvas = canvas * mask.any(dim=1).to(canvas.dtype)[:, None, None, None]
        return (canvas, logits[:, : self.num_depth_bins]) if return_depth else canvas


def depth_bin_targets(points: Tensor, batch_index: Tensor, intrinsics: Tensor, T_lidar_from_camera: Tensor,
                      bev_aug: Tensor, camera_mask: Tensor, image_size: tuple[int, int], feature_size: tuple[int, int],
                      depths_m: Tensor) -> Tensor:
    """The depth bin each image-feature cell of each present camera sees: that of the nearest LiDAR
    point of its frame projected into the cell, -1 where none falls (BEVDepth's depth labels).

    A point goes back through the frame's LiDAR-frame augmentation and the camera's extrinsics to
    the camera frame, in front of it by at least the first bin's depth, then through the augmented
    K to a pixel; cell (v, u) covers the pixels whose centres `frustum_points` puts in it. The bin
    is the nearest of the (evenly spaced) `depths_m`; points beyond the last bin by more than half
    a step are left out.

    Args:
        points: (P, >=3) float points of the batch (keyframe LiDAR frame, augmented).
        batch_index: (P,) int64 frame of each point.
        intrinsics, T_lidar_from_camera: (B, Ncam, 3, 3) and (B, Ncam, 4, 4), as CameraInputs.
        bev_aug: (B, 4, 4) the LiDAR-frame augmentation of each frame.
        camera_mask: (B, Ncam) bool, the present cameras.
        image_size: (H, W) pixels; feature_size: (fh, fw) cells.
        depths_m: (D,) depth of each bin, evenly spaced.

    Returns:
        (Nv, fh, fw) int64, Nv the present cameras in (frame, camera) order.
    """
    (H, W), (fh, fw) = image_size, feature_size
    B, N = camera_mask.shape
    depths = depths_m.to(torch.float64)
    step = float(depths[1] - depths[0]) if len(depths) > 1 else 1.0
    out = []
    for b, n in torch.nonzero(camera_mask.to(torch.bool)).tolist():  # (frame, camera) order, as `valid` in forward
        T = (bev_aug[b].to(torch.float64) @ T_lidar_from_camera[b, n].to(torch.float64))
        camera_from_lidar = torch.linalg.inv(T)
        p = points[batch_index == b, :3].to(torch.float64)
        cam = p @ camera_from_lidar[:3, :3].T + camera_from_lidar[:3, 3]
        z = cam[:, 2]
        ahead = z >= float(depths[0])
        pix = cam[ahead] @ intrinsics[b, n].to(torch.float64).T
        u, v, z = pix[:, 0] / pix[:, 2], pix[:, 1] / pix[:, 2], z[ahead]
        cu = torch.floor((u + 0.5) * fw / W).long()
        cv = torch.floor((v + 0.5) * fh / H).long()
        k = torch.round((z - depths[0]) / step).long()
        ok = (cu >= 0) & (cu < fw) & (cv >= 0) & (cv < fh) & (k < len(depths))
        nearest = torch.full((fh * fw,), float("inf"), dtype=torch.float64, device=points.device)
        nearest = nearest.scatter_reduce(0, cv[ok] * fw + cu[ok], z[ok], reduce="amin")
        seen = torch.isfinite(nearest)
        bins = torch.full((fh * fw,), -1, dtype=torch.long, device=points.device)
        bins[seen] = torch.round((nearest[seen] - depths[0]) / step).long()
        out.append(bins.view(fh, fw))
    if not out:
        return torch.zeros((0, fh, fw), dtype=torch.long, device=points.device)
    return torch.stack(out)
