"""A spinning multi-beam LiDAR, simulated by vectorised ray casting.

Rays form a (beam, azimuth) grid in the LiDAR frame: beam elevations from `LidarConfig`,
`azimuth_steps` azimuths per revolution with a random phase per sweep (so accumulated
sweeps do not sample the same angles). Every ray is cast at the sweep's own timestamp:
boxes at their poses then, the sensor at the ego pose then (an ideally motion-compensated
sweep). Each box is tested only against the rays of its azimuth sector and elevation band;
the ground is the plane z = 0 of the global frame. The nearest hit wins (occlusion); range
noise is Gaussian truncated at 3 sigma; rays with no hit in [min_range, max_range] are
dropped. Intensity = surface base intensity x (0.35 + 0.65 |cos incidence|) x log-normal
noise, clipped to 0-255; the ground's base intensity comes from the material raster (lane
markings are bright).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.geometry import invert_transform
from cm3d_pipeline.synth.config import LidarConfig
from cm3d_pipeline.synth.ground import GroundRaster
from cm3d_pipeline.synth.profiles import GROUND_MATERIALS
from cm3d_pipeline.synth.raycast import ray_box, ray_ground
from cm3d_pipeline.synth.world import BoxArrays

GROUND_HIT = -1


@dataclass(frozen=True)
class SweepResult:
    """One simulated sweep.

    Attributes:
        points: (N, 4) float32 x, y, z (metres, LiDAR frame), intensity (0-255).
        ring: (N,) float32 beam index, 0 = lowest beam.
        hit: (N,) int64 index into the surface boxes of the box each point lies on,
            GROUND_HIT (-1) for the ground.
    """

    points: NDArray
    ring: NDArray
    hit: NDArray


def _box_sector(cfg: LidarConfig, T_lidar_from_global: NDArray, origin: NDArray, centre: NDArray, size: NDArray,
                yaw: float, elev: NDArray, phase: float) -> tuple[slice, NDArray] | None:
    """Beams (a slice) and azimuth columns (indices) whose rays may hit a box; None if out of range."""
    l, w, h = size
    c, s = np.cos(yaw), np.sin(yaw)
    lx = np.array([1, -1, -1, 1]) * l / 2
    ly = np.array([1, 1, -1, -1]) * w / 2
    corners = np.stack([centre[0] + c * lx - s * ly, centre[1] + s * lx + c * ly, np.full(4, centre[2])], axis=1)
    local = corners @ T_lidar_from_global[:3, :3].T + T_lidar_from_global[:3, 3]
    centre_l = T_lidar_from_global[:3, :3] @ centre + T_lidar_from_global[:3, 3]
    r_corner = np.hypot(local[:, 0], local[:, 1])
    # distance from the sensor axis to the footprint (0 when the sensor is above or inside it)
    rel = origin[:2] - centre[:2]
    bx = abs(c * rel[0] + s * rel[1]) - l / 2
    by = abs(-s * rel[0] + c * rel[1]) - w / 2
    r_min = float(np.hypot(max(bx, 0.0), max(by, 0.0)))
    if r_min > cfg.max_range_m:
        return None
    dz_lo, dz_hi = centre_l[2] - h / 2, centre_l[2] + h / 2
    r_max = float(r_corner.max())
    e_lo = np.arctan2(dz_lo, r_min if dz_lo < 0 else r_max)
    e_hi = np.arctan2(dz_hi, r_min if dz_hi > 0 else r_max)
    b0 = int(np.searchsorted(elev, e_lo - 1e-6, side="left"))
    b1 = int(np.searchsorted(elev, e_hi + 1e-6, side="right"))
    if b1 <= b0:
        return None
    n = cfg.azimuth_steps
    if r_min == 0.0:
        return slice(b0, b1), np.arange(n)
    az_c = np.arctan2(centre_l[1], centre_l[0])
    delta = np.angle(np.exp(1j * (np.arctan2(local[:, 1], local[:, 0]) - az_c)))
    step = cfg.azimuth_step_rad
    k0 = int(np.floor((az_c + delta.min() - phase) / step))
    k1 = int(np.ceil((az_c + delta.max() - phase) / step))
    return slice(b0, b1), np.arange(k0, k1 + 1) % n


def ray_directions(cfg: LidarConfig, phase: float) -> NDArray:
    """(num_beams, azimuth_steps, 3) unit ray directions in the LiDAR frame."""
    elev = cfg.elevations_rad
    az = phase + np.arange(cfg.azimuth_steps) * cfg.azimuth_step_rad
    ce = np.cos(elev)[:, None]
    return np.stack([ce * np.cos(az)[None], ce * np.sin(az)[None], np.broadcast_to(np.sin(elev)[:, None], (len(elev), len(az)))],
                    axis=-1)


def simulate_sweep(cfg: LidarConfig, T_global_from_lidar: NDArray, boxes: BoxArrays, ground: GroundRaster,
                   rng: np.random.Generator) -> SweepResult:
    """Cast one revolution of rays against the surface boxes and the ground.

    Args:
        cfg: the LiDAR model.
        T_global_from_lidar: (4, 4) sensor pose at the sweep time.
        boxes: surface boxes at the sweep time (global frame).
        ground: material raster for the ground's intensity.
        rng: generator for the azimuth phase and the noise (drawn in a fixed order).
    """
    phase = float(rng.uniform(0.0, cfg.azimuth_step_rad))
    dirs_l = ray_directions(cfg, phase)
    R = T_global_from_lidar[:3, :3]
    origin = T_global_from_lidar[:3, 3]
    dirs_g = dirs_l @ R.T
    nb, na = dirs_l.shape[:2]
    best = ray_ground(origin, dirs_g.reshape(-1, 3)).reshape(nb, na)
    hit = np.full((nb, na), GROUND_HIT, dtype=np.int64)
    cos_inc = np.abs(dirs_g[..., 2])
    T_lidar_from_global = invert_transform(T_global_from_lidar)
    elev = cfg.elevations_rad
    for b in range(len(boxes)):
        sector = _box_sector(cfg, T_lidar_from_global, origin, boxes.centre[b], boxes.size[b], float(boxes.yaw[b]), elev, phase)
        if sector is None:
            continue
        rows, cols = sector
        sub = dirs_g[rows][:, cols]
        t, ci = ray_box(origin, sub.reshape(-1, 3), boxes.centre[b], boxes.size[b], float(boxes.yaw[b]))
        t, ci = t.reshape(sub.shape[:2]), ci.reshape(sub.shape[:2])
        view = best[rows][:, cols]
        closer = t < view
        if not closer.any():
            continue
        r_idx, c_idx = np.nonzero(closer)
        r_abs = r_idx + rows.start
        c_abs = cols[c_idx]
        best[r_abs, c_abs] = t[r_idx, c_idx]
        hit[r_abs, c_abs] = b
        cos_inc[r_abs, c_abs] = ci[r_idx, c_idx]
    return _to_points(cfg, dirs_l, dirs_g, origin, best, hit, cos_inc, boxes, ground, rng)


def _to_points(cfg: LidarConfig, dirs_l: NDArray, dirs_g: NDArray, origin: NDArray, best: NDArray, hit: NDArray,
               cos_inc: NDArray, boxes: BoxArrays, ground: GroundRaster, rng: np.random.Generator) -> SweepResult:
    """Noise, range gating, intensity; points ordered by azimuth, then beam (a spinning sensor's order)."""
    nb, na = best.shape
    t = best.T.reshape(-1)  # (azimuth, beam) order
    hit_f = hit.T.reshape(-1)
    cos_f = cos_inc.T.reshape(-1)
    d_l = dirs_l.transpose(1, 0, 2).reshape(-1, 3)
    ring = np.tile(np.arange(nb, dtype=np.float32), na)
    noise = np.clip(rng.normal(0.0, 1.0, t.shape), -3.0, 3.0) * cfg.range_noise_std_m
    keep = np.isfinite(t) & (t >= cfg.min_range_m) & (t <= cfg.max_range_m)
    t, hit_f, cos_f, d_l, ring, noise = (a[keep] for a in (t, hit_f, cos_f, d_l, ring, noise))
    r = t + noise
    xyz = d_l * r[:, None]
    base = np.empty(len(t))
    on_ground = hit_f == GROUND_HIT
    if on_ground.any():
        d_g = dirs_g.transpose(1, 0, 2).reshape(-1, 3)[keep][on_ground]
        ground_xy = origin[:2] + d_g[:, :2] * t[on_ground, None]
        materials = np.array([m.intensity for m in GROUND_MATERIALS])
        base[on_ground] = materials[ground.material_at(ground_xy)]
    base[~on_ground] = boxes.intensity[hit_f[~on_ground]]
    gain = np.exp(rng.normal(0.0, cfg.intensity_noise, len(t)))
    intensity = np.clip(base * (0.35 + 0.65 * cos_f) * gain, 0.0, 255.0)
    points = np.concatenate([xyz, intensity[:, None]], axis=1).astype(np.float32)
    return SweepResult(points, ring, hit_f)
