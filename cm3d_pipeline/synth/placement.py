"""Placing objects without overlaps: sizes, colours and the accept-or-retry rule.

A `Placer` owns the scene's occupancy (every footprint at every sample time, the ego's
included) and the list of accepted tracks. A candidate is accepted when its footprint keeps
`min_gap_m` clearance from everything already placed at every sample time and its position
at the first keyframe lies within `placement_radius_m` of the ego's path; otherwise the
caller draws another candidate, up to `max_tries` times.
"""

from __future__ import annotations

import logging
from typing import Callable

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.synth._occupancy import Occupancy
from cm3d_pipeline.synth.config import SynthConfig
from cm3d_pipeline.synth.polyline import Polyline
from cm3d_pipeline.synth.profiles import CLASS_PROFILES
from cm3d_pipeline.synth.world import BGR, Motion, Track, track_id_for

log = logging.getLogger(__name__)

EGO_SIZE_LWH_M = (4.1, 1.75, 1.56)
EGO_CENTRE_AHEAD_M = 1.3  # box centre ahead of the ego origin (rear axle), metres
EGO_CLEARANCE_M = 0.5  # extra clearance around the ego


def ego_footprint_pose(ego: Motion, t_s: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """Centre (x, y) and yaw of the ego's body footprint at times t_s."""
    x, y, yaw = ego.pose(t_s)
    return x + EGO_CENTRE_AHEAD_M * np.cos(yaw), y + EGO_CENTRE_AHEAD_M * np.sin(yaw), yaw


class Placer:
    """Accepts or rejects candidate objects and collects the accepted tracks.

    Args:
        scene_name: prefix of the track ids.
        config: generator configuration (population knobs, timing).
        ego: the ego's motion; its footprint is taken first.
        rng: the scene's generator.
    """

    def __init__(self, scene_name: str, config: SynthConfig, ego: Motion, rng: np.random.Generator) -> None:
        self.scene_name = scene_name
        self.config = config
        self.pop = config.population
        self.rng = rng
        timing = config.timing
        # twice the sweep rate: crossing objects cannot pass through each other between samples
        self.times_s = np.linspace(0.0, timing.duration_s, 2 * (timing.num_sweeps - 1) + 1)
        self.t_ref_s = timing.keyframe_sweep_indices[0] * timing.sweep_period_ns * 1e-9
        self.occupancy = Occupancy(self.times_s, self.pop.min_gap_m)
        ex, ey, eyaw = ego_footprint_pose(ego, self.times_s)
        self.ego_xy = np.stack([ex, ey], axis=1)
        self.occupancy.take(ex, ey, eyaw, EGO_SIZE_LWH_M[0], EGO_SIZE_LWH_M[1], extra_m=EGO_CLEARANCE_M)
        self.tracks: list[Track] = []

    # -- sampling helpers -----------------------------------------------------------------------
    def size(self, cls: str, rider: bool | None = None) -> tuple[float, float, float]:
        """A (length, width, height) drawn log-normally around the class mean (truncated at 2.5 sigma)."""
        prof = CLASS_PROFILES[cls]
        l, w, h = prof.mean_lwh_m
        if rider is not None:
            h += prof.rider_height_m[0] if rider else prof.rider_height_m[1]
        z = np.clip(self.rng.normal(0.0, 1.0, 3), -2.5, 2.5)
        common = np.clip(self.rng.normal(0.0, 1.0), -2.5, 2.5)  # big cars are big in every direction
        f = np.exp(self.pop.size_spread * (0.6 * common + 0.8 * z))
        return (float(l * f[0]), float(w * f[1]), float(h * f[2]))

    def colour(self, cls: str) -> BGR:
        """A body colour from the class palette, jittered by up to +-14 per channel."""
        palette = CLASS_PROFILES[cls].colours_bgr
        base = np.asarray(palette[int(self.rng.integers(len(palette)))], dtype=np.int64)
        c = np.clip(base + self.rng.integers(-14, 15, 3), 0, 255)
        return (int(c[0]), int(c[1]), int(c[2]))

    def speed(self, cls: str) -> float:
        """A speed (m/s) drawn uniformly from the class's moving-speed range."""
        lo, hi = CLASS_PROFILES[cls].speed_range_mps
        return float(self.rng.uniform(lo, hi))

    def heading_noise(self) -> float:
        """A yaw offset (rad) about the path heading, Gaussian with heading_noise_deg."""
        return float(np.radians(self.rng.normal(0.0, self.pop.heading_noise_deg)))

    def near_ego(self, path: Polyline, s_lo: float = 0.0, s_hi: float | None = None) -> NDArray:
        """Arc lengths of the vertices of `path` (within [s_lo, s_hi]) close enough to the ego's path."""
        s_hi = path.length if s_hi is None else s_hi
        keep = (path.s >= s_lo) & (path.s <= s_hi)
        pts = path.points_xy[keep]
        if len(pts) == 0:
            return np.zeros(0)
        d = np.min(np.linalg.norm(pts[:, None, :] - self.ego_xy[None, ::4, :], axis=2), axis=1)
        return path.s[keep][d <= self.pop.placement_radius_m]

    def pick(self, candidates: NDArray) -> float | None:
        """A random candidate arc length jittered by +-0.25 m, or None when there is none."""
        if len(candidates) == 0:
            return None
        return float(candidates[int(self.rng.integers(len(candidates)))] + self.rng.uniform(-0.25, 0.25))

    # -- accepting ------------------------------------------------------------------------------
    def fits(self, motion: Motion, size: tuple[float, float, float]) -> bool:
        """Whether `motion` with footprint `size` is near the ego and clear of everything placed."""
        x, y, yaw = motion.pose(self.times_s)
        rx, ry, _ = motion.pose(self.t_ref_s)
        if np.min(np.hypot(self.ego_xy[:, 0] - rx, self.ego_xy[:, 1] - ry)) > self.pop.placement_radius_m:
            return False
        return self.occupancy.fits(x, y, yaw, size[0], size[1])

    def add(self, cls: str, motion: Motion, size: tuple[float, float, float], attribute: str) -> Track:
        """Take the footprint and append the track (call `fits` first)."""
        x, y, yaw = motion.pose(self.times_s)
        self.occupancy.take(x, y, yaw, size[0], size[1])
        instance = len(self.tracks) + 1
        prof = CLASS_PROFILES[cls]
        track = Track(instance, track_id_for(self.scene_name, instance), cls, size, motion, attribute, self.colour(cls),
                      float(prof.intensity * self.rng.uniform(0.75, 1.25)))
        self.tracks.append(track)
        return track

    def try_place(self, what: str, draw: Callable[[], tuple[str, Motion, tuple[float, float, float], str] | None]) -> Track | None:
        """Call `draw` up to max_tries times; add the first candidate that fits.

        Args:
            what: a description for the log when nothing fits.
            draw: returns (class, motion, size, attribute), or None when no candidate exists.
        """
        for _ in range(self.pop.max_tries):
            candidate = draw()
            if candidate is None:
                continue
            cls, motion, size, attribute = candidate
            if self.fits(motion, size):
                return self.add(cls, motion, size, attribute)
        log.debug("scene %s: no room for %s after %d tries", self.scene_name, what, self.pop.max_tries)
        return None

    def try_place_group(self, what: str, draw: Callable[[], list[tuple[str, Motion, tuple[float, float, float], str]] | None]
                        ) -> list[Track]:
        """Like `try_place` for objects that must be placed together (a truck and its trailer)."""
        for _ in range(self.pop.max_tries):
            group = draw()
            if not group:
                continue
            snapshot = self.occupancy.snapshot()
            placed = []
            for cls, motion, size, attribute in group:
                if not self.fits(motion, size):
                    break
                x, y, yaw = motion.pose(self.times_s)
                self.occupancy.take(x, y, yaw, size[0], size[1])
                placed.append((cls, motion, size, attribute))
            self.occupancy.restore(snapshot)
            if len(placed) == len(group):
                return [self.add(*member) for member in group]
        log.debug("scene %s: no room for %s after %d tries", self.scene_name, what, self.pop.max_tries)
        return []
