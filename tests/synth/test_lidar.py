"""The simulated LiDAR: points on surfaces, nearest hit wins, ranges, rings, intensities."""

from __future__ import annotations

import numpy as np
import pytest

from cm3d_pipeline.geometry import make_transform, transform_points, yaw_to_quat
from cm3d_pipeline.synth.config import LidarConfig
from cm3d_pipeline.synth.generate import sensor_boxes
from cm3d_pipeline.synth.ground import build_ground
from cm3d_pipeline.synth.lidar import GROUND_HIT, ray_directions, simulate_sweep
from cm3d_pipeline.synth.raycast import first_hits
from cm3d_pipeline.synth.world import BoxArrays

NOISE_BOUND_M = 3 * LidarConfig().range_noise_std_m + 1e-4


def _boxes(centres, sizes) -> BoxArrays:
    n = len(centres)
    return BoxArrays(np.asarray(centres, float), np.asarray(sizes, float), np.zeros(n), np.arange(1, n + 1),
                     np.full(n, 30.0), np.zeros((n, 3), np.uint8))


def box_signed_distance(points: np.ndarray, boxes: BoxArrays) -> np.ndarray:
    """(B, N) signed distance of points to each box surface (negative inside)."""
    d = points[None, :, :3] - boxes.centre[:, None, :]
    c, s = np.cos(boxes.yaw)[:, None], np.sin(boxes.yaw)[:, None]
    local = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], d[..., 2]], axis=-1)
    q = np.abs(local) - boxes.size[:, None, :] / 2
    outside = np.linalg.norm(np.maximum(q, 0), axis=-1)
    return outside + np.minimum(q.max(axis=-1), 0)


@pytest.fixture(scope="module")
def flat_ground(default_scene):
    return build_ground(default_scene.network, np.random.default_rng(0))


def _sweep(cfg: LidarConfig, boxes: BoxArrays, ground, seed: int = 0):
    T = make_transform(yaw_to_quat(0.3), np.array([1000.0, 1000.0, 1.84]))
    return T, simulate_sweep(cfg, T, boxes, ground, np.random.default_rng(seed))


def test_a_box_behind_a_big_box_is_hidden(flat_ground) -> None:
    cfg = LidarConfig()
    yaw = 0.3
    ahead = lambda r, z: [1000 + r * np.cos(yaw), 1000 + r * np.sin(yaw), z]  # noqa: E731
    small = _boxes([ahead(25.0, 0.8)], [[2.0, 2.0, 1.6]])
    both = BoxArrays.concat([small, _boxes([ahead(12.0, 2.0)], [[2.5, 8.0, 4.0]])])
    _, alone = _sweep(cfg, small, flat_ground)
    _, hidden = _sweep(cfg, both, flat_ground)
    assert np.sum(alone.hit == 0) > 50
    assert np.sum(hidden.hit == 0) == 0
    assert np.sum(hidden.hit == 1) > np.sum(alone.hit == 0)


def test_ranges_rings_intensities_and_ground(flat_ground) -> None:
    cfg = LidarConfig(num_beams=16, azimuth_steps=720)
    T, sweep = _sweep(cfg, _boxes([[1010.0, 1004.0, 1.0]], [[4.5, 1.9, 2.0]]), flat_ground)
    r = np.linalg.norm(sweep.points[:, :3], axis=1)
    assert r.min() >= cfg.min_range_m - NOISE_BOUND_M and r.max() <= cfg.max_range_m + NOISE_BOUND_M
    assert sweep.ring.min() >= 0 and sweep.ring.max() <= 15 and sweep.points.dtype == np.float32
    assert 0 <= sweep.points[:, 3].min() and sweep.points[:, 3].max() <= 255
    ground = transform_points(T, sweep.points[sweep.hit == GROUND_HIT].astype(np.float64))
    assert np.abs(ground[:, 2]).max() < NOISE_BOUND_M
    # upward beams see nothing on an empty plain: no point comes from them
    up = cfg.elevations_rad > 0
    assert not np.isin(sweep.ring[sweep.hit == GROUND_HIT], np.nonzero(up)[0]).any()


def test_every_scene_point_is_the_first_hit_along_its_ray(default_scene, flat_ground) -> None:
    cfg = default_scene.config.lidar
    t = default_scene.keyframe_times_ns[1]
    T = default_scene.ego_pose(t) @ cfg.T_ego_from_lidar
    boxes = sensor_boxes(default_scene, t, cfg.ego_body)
    sweep = simulate_sweep(cfg, T, boxes, flat_ground, np.random.default_rng(1))
    pts = transform_points(T, sweep.points.astype(np.float64))[:, :3]
    origin = T[:3, 3]
    rng = np.random.default_rng(0)
    pick = rng.choice(len(pts), size=min(6000, len(pts)), replace=False)
    rel = pts[pick] - origin
    r = np.linalg.norm(rel, axis=1)
    t_first, index, _ = first_hits(origin, rel / r[:, None], boxes)
    assert np.abs(t_first - r).max() < NOISE_BOUND_M + 1e-3  # nothing nearer along the ray: occlusion is exact
    assert np.array_equal(index, sweep.hit[pick])
    # and each point lies on the surface it hit: a box face or the ground plane
    on_box = sweep.hit[pick] >= 0
    dist = box_signed_distance(pts[pick][on_box], boxes)
    assert np.abs(dist[sweep.hit[pick][on_box], np.arange(on_box.sum())]).max() < NOISE_BOUND_M + 1e-3
    assert np.abs(pts[pick][~on_box, 2]).max() < NOISE_BOUND_M


def test_sector_culling_misses_no_hit(default_scene, flat_ground) -> None:
    cfg = LidarConfig(num_beams=16, azimuth_steps=540)
    t = default_scene.keyframe_times_ns[0]
    T = default_scene.ego_pose(t) @ cfg.T_ego_from_lidar
    boxes = sensor_boxes(default_scene, t, cfg.ego_body)
    sweep = simulate_sweep(cfg, T, boxes, flat_ground, np.random.default_rng(5))
    phase = np.random.default_rng(5).uniform(0.0, cfg.azimuth_step_rad)  # the sweep's first draw
    dirs = ray_directions(cfg, phase).transpose(1, 0, 2).reshape(-1, 3) @ T[:3, :3].T  # azimuth-major, like the points
    t_hit, index, _ = first_hits(T[:3, 3], dirs, boxes)  # every ray against every box, no culling
    kept = np.isfinite(t_hit) & (t_hit >= cfg.min_range_m) & (t_hit <= cfg.max_range_m)
    assert np.array_equal(index[kept], sweep.hit)
