"""Hand-built cases for the geometric building blocks: polylines, ray casting, overlap, paint order."""

from __future__ import annotations

import numpy as np
import pytest

from cm3d_pipeline.synth._occupancy import Occupancy, footprint_corners, rectangles_overlap
from cm3d_pipeline.synth._painter import paint_order
from cm3d_pipeline.synth.polyline import Polyline
from cm3d_pipeline.synth.raycast import first_hits, ray_box, ray_ground
from cm3d_pipeline.synth.render import clip_near
from cm3d_pipeline.synth.world import BoxArrays


def _boxes(centres, sizes, yaws) -> BoxArrays:
    n = len(yaws)
    return BoxArrays(np.asarray(centres, float), np.asarray(sizes, float), np.asarray(yaws, float),
                     np.arange(1, n + 1), np.full(n, 30.0), np.zeros((n, 3), np.uint8))


def test_polyline_pose_is_continuous_and_extrapolates_straight() -> None:
    theta = np.linspace(0, np.pi / 2, 60)
    arc = Polyline(np.stack([10 * np.sin(theta), 10 - 10 * np.cos(theta)], axis=1))  # quarter circle, radius 10
    assert arc.length == pytest.approx(np.pi * 5, rel=1e-3)
    _, _, yaw = arc.pose_at(np.linspace(0, arc.length, 500))
    assert np.max(np.abs(np.diff(yaw))) < 0.01  # no jumps at vertices
    x, y, yaw_end = arc.pose_at(arc.length + 2.0)
    assert (float(x), float(y)) == pytest.approx((10.0, 12.0), abs=0.02)
    s, lateral = arc.project(np.array([[0.0, 10.0]]))  # the circle's centre is 10 m to the left
    assert lateral[0] == pytest.approx(10.0, abs=0.05)


def test_ray_box_slab_cases() -> None:
    origin = np.zeros(3)
    dirs = np.array([[1.0, 0, 0], [0, 1.0, 0], [-1.0, 0, 0]])
    t, cos_inc = ray_box(origin, dirs, np.array([5.0, 0, 0]), np.array([2.0, 2.0, 2.0]), 0.0)
    assert t[0] == pytest.approx(4.0) and cos_inc[0] == pytest.approx(1.0)
    assert np.isinf(t[1]) and np.isinf(t[2])
    # a box rotated by 45 degrees presents its corner: the ray enters at centre - half diagonal
    t, _ = ray_box(origin, dirs[:1], np.array([5.0, 0, 0]), np.array([2.0, 2.0, 2.0]), np.pi / 4)
    assert t[0] == pytest.approx(5.0 - np.sqrt(2.0))
    # an origin inside the box sees nothing of it
    t, _ = ray_box(np.array([5.0, 0, 0]), dirs, np.array([5.0, 0, 0]), np.array([2.0, 2.0, 2.0]), 0.0)
    assert np.isinf(t).all()
    down = np.array([[np.cos(-0.3), 0, np.sin(-0.3)], [1.0, 0, 0]])
    tg = ray_ground(np.array([0, 0, 2.0]), down)
    assert tg[0] == pytest.approx(2.0 / np.sin(0.3)) and np.isinf(tg[1])


def test_first_hit_takes_the_nearest_box() -> None:
    boxes = _boxes([[10, 0, 1], [20, 0, 1]], [[2, 2, 2], [2, 2, 2]], [0, 0])
    t, index, _ = first_hits(np.array([0, 0, 1.0]), np.array([[1.0, 0, 0], [0, 1.0, 0]]), boxes)
    assert index.tolist() == [0, -2] and t[0] == pytest.approx(9.0)


def test_rectangle_overlap_and_occupancy_over_time() -> None:
    a = footprint_corners(np.array(0.0), np.array(0.0), np.array(0.0), 4.0, 2.0)
    b = footprint_corners(np.array(2.5), np.array(0.0), np.array(np.pi / 2), 4.0, 2.0)
    c = footprint_corners(np.array(3.0), np.array(3.0), np.array(np.pi / 4), 4.0, 2.0)
    assert bool(rectangles_overlap(a, b))
    assert not bool(rectangles_overlap(a, c))  # bounding circles overlap, rectangles do not
    occ = Occupancy(np.linspace(0, 2, 5), margin_m=0.3)
    occ.take(np.array(0.0), np.array(0.0), np.array(0.0), 4.0, 2.0)
    t = occ.times_s
    # drives into the parked box at t = 2 s: rejected although it starts clear
    assert not occ.fits(20.0 - 8.0 * t, np.zeros_like(t), np.full_like(t, np.pi), 4.0, 2.0)
    assert occ.fits(20.0 - 2.0 * t, np.zeros_like(t), np.full_like(t, np.pi), 4.0, 2.0)


def test_paint_order_handles_a_long_box_beside_a_short_one() -> None:
    # camera at the origin; a long bus starts 4 m ahead and hides part of a car behind its near
    # end, yet the bus's centre is farther than the car's: sorting by distance would paint the
    # bus first and the car over it
    bus = footprint_corners(np.array(10.0), np.array(3.25), np.array(0.0), 12.0, 2.5)
    car = footprint_corners(np.array(5.0), np.array(7.0), np.array(0.0), 4.0, 1.8)
    dist = np.array([np.hypot(10, 3.25), np.hypot(5, 7)])
    assert dist[0] > dist[1]
    rects = np.array([[0, 0, 100, 100], [50, 50, 150, 150]])
    assert paint_order(np.stack([bus, car]), np.zeros(2), dist, rects) == [1, 0]  # car first, then the bus over it
    # with no image overlap the order is simply far to near
    apart = np.array([[0, 0, 10, 10], [50, 50, 150, 150]])
    assert paint_order(np.stack([bus, car]), np.zeros(2), dist, apart) == [0, 1]


def test_near_plane_clipping() -> None:
    quad = np.array([[-1, 0, -1.0], [1, 0, -1.0], [1, 0, 3.0], [-1, 0, 3.0]])
    clipped = clip_near(quad, 0.1)
    assert len(clipped) == 4 and clipped[:, 2].min() == pytest.approx(0.1)
    assert len(clip_near(quad - [0, 0, 10], 0.1)) == 0
