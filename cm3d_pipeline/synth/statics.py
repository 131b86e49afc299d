"""Unlabelled static clutter: building facades beyond the sidewalks and street poles at the kerb.

Clutter makes the data realistic for the labeling stages: LiDAR returns and image regions
that belong to no class (a mask that leaks onto a facade, a BEV segment that is a wall).
"""

from __future__ import annotations

import numpy as np

from cm3d_pipeline.synth._occupancy import Occupancy
from cm3d_pipeline.synth.profiles import BUILDING, POLE
from cm3d_pipeline.synth.roads import RoadNetwork
from cm3d_pipeline.synth.world import StaticBox

_FACADES = ((150, 160, 175), (120, 135, 160), (90, 100, 140), (175, 180, 185), (110, 120, 120), (160, 150, 140))
POLE_SIZE_M = (0.25, 0.25, 7.0)


def _jitter(rng: np.random.Generator, colour: tuple[int, int, int], amount: int) -> tuple[int, int, int]:
    c = np.clip(np.asarray(colour) + rng.integers(-amount, amount + 1, 3), 0, 255)
    return (int(c[0]), int(c[1]), int(c[2]))


def build_statics(net: RoadNetwork, occupancy: Occupancy, rng: np.random.Generator) -> list[StaticBox]:
    """Buildings along both sides of both roads and poles along the sidewalks.

    Every box is registered in `occupancy` (static over all times), so objects placed later
    never intersect clutter. Returns the boxes in a deterministic order.
    """
    out: list[StaticBox] = []
    c = net.config
    if c.buildings:
        main_off = c.kerb_offset_m + c.sidewalk_width_m
        cross_off = net.cross_kerb_offset_m + c.sidewalk_width_m
        main_gap = net.cross_kerb_offset_m + c.sidewalk_width_m + 2.0
        cross_gap = c.kerb_offset_m + c.sidewalk_width_m + 2.0
        for side in (-1.0, 1.0):
            out += _building_row(net, occupancy, rng, "main", c.main_half_length_m, main_off, main_gap, side)
            out += _building_row(net, occupancy, rng, "cross", c.cross_half_length_m, cross_off, cross_gap, side)
    if c.poles:
        out += _poles(net, occupancy, rng)
    return out


def _road_pose(net: RoadNetwork, road: str, t: float, lateral_m: float) -> tuple[float, float, float]:
    if road == "main":
        p = net.main_point(np.array([t]), lateral_m)[0]
        yaw = net.main_heading_rad + net.curvature_per_m * t
    else:
        p = net.cross_point(np.array([t]), lateral_m)[0]
        yaw = net.main_heading_rad + np.pi / 2
    return float(p[0]), float(p[1]), float(yaw)


def _building_row(net: RoadNetwork, occupancy: Occupancy, rng: np.random.Generator, road: str, half_length: float,
                  offset_m: float, junction_gap_m: float, side: float) -> list[StaticBox]:
    """Buildings in a row along one side of a road, leaving the junction corridor free."""
    out = []
    t = -half_length + float(rng.uniform(0.0, 6.0))
    while t < half_length:
        length = float(rng.uniform(8.0, 22.0))
        depth = float(rng.uniform(8.0, 14.0))
        height = float(rng.uniform(5.0, 16.0))
        setback = float(rng.uniform(0.5, 3.0))
        centre_t = t + length / 2
        t += length + float(rng.uniform(2.0, 8.0))
        if abs(centre_t) < junction_gap_m + length / 2 or abs(centre_t) > half_length:
            continue
        x, y, yaw = _road_pose(net, road, centre_t, side * (offset_m + setback + depth / 2))
        if not occupancy.fits(x, y, yaw, length, depth):
            continue
        occupancy.take(x, y, yaw, length, depth)
        colour = _jitter(rng, _FACADES[int(rng.integers(len(_FACADES)))], 10)
        out.append(StaticBox("building", (x, y, height / 2), (length, depth, height), yaw, colour,
                             BUILDING.intensity * float(rng.uniform(0.8, 1.2))))
    return out


def _poles(net: RoadNetwork, occupancy: Occupancy, rng: np.random.Generator) -> list[StaticBox]:
    """Street poles 0.5 m behind the kerb, every `pole_spacing_m` along each sidewalk."""
    c = net.config
    out = []
    l, w, h = POLE_SIZE_M
    lane_xy, _ = net.lane_poses()
    for path, half in net.sidewalks():
        mid_x, mid_y, mid_yaw = (float(v) for v in path.pose_at(path.length / 2))
        side = _side_of_road(lane_xy, np.array([mid_x, mid_y]), mid_yaw)
        kerb_path = path.offset(side * (half - 0.5))
        s = float(rng.uniform(2.0, c.pole_spacing_m))
        while s < kerb_path.length - 1.0:
            x, y, yaw = (float(v) for v in kerb_path.pose_at(s))
            s += c.pole_spacing_m
            if not occupancy.fits(x, y, yaw, l, w):
                continue
            occupancy.take(x, y, yaw, l, w)
            out.append(StaticBox("pole", (x, y, h / 2), POLE_SIZE_M, yaw, POLE.colour_bgr, POLE.intensity))
    return out


def _side_of_road(lane_xy: np.ndarray, xy: np.ndarray, yaw: float) -> float:
    """+1 if the road (the nearest lane vertex) lies to the left of a point heading `yaw`, else -1."""
    nearest = lane_xy[int(np.argmin(np.sum((lane_xy - xy) ** 2, axis=1)))]
    rel = nearest - xy
    return 1.0 if (np.cos(yaw) * rel[1] - np.sin(yaw) * rel[0]) > 0 else -1.0
