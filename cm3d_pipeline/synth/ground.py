"""The ground as a bird's-eye raster: material per cell (for LiDAR intensity) and colour (for cameras).

The raster covers the road network plus a margin, at `resolution_m` per cell, in the global
frame: cell (row, col) has its centre at (x0 + col * res, y0 + row * res). Materials index
`profiles.GROUND_MATERIALS` (0 terrain, 1 asphalt, 2 sidewalk, 3 white marking, 4 yellow
marking); everything outside the raster is terrain. Markings: a double yellow centre line,
dashed white lane dividers, solid white edge lines, stop lines and zebra crossings at the
junction.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.synth.profiles import GROUND_MATERIALS
from cm3d_pipeline.synth.roads import RoadNetwork

TERRAIN, ASPHALT, SIDEWALK, MARKING, MARKING_YELLOW = range(5)
_SHIFT = 3  # sub-pixel bits for cv2.fillPoly
_LINE_M = 0.15


@dataclass(frozen=True)
class GroundRaster:
    """Bird's-eye material and colour rasters of the flat ground (z = 0, global frame).

    Attributes:
        origin_xy: global (x, y) of the centre of cell (0, 0), metres.
        resolution_m: cell size, metres.
        material: (H, W) uint8 material index.
        colour: (H, W, 3) uint8 BGR colour (with texture noise).
        colour_far: the colour raster box-filtered over 8x8 cells, sampled for distant ground
            so that far markings and texture do not alias.
    """

    origin_xy: NDArray
    resolution_m: float
    material: NDArray
    colour: NDArray
    colour_far: NDArray

    def cell_coords(self, xy: NDArray) -> tuple[NDArray, NDArray]:
        """Fractional (col, row) raster coordinates of global points (..., 2), float32."""
        xy = np.asarray(xy, dtype=np.float64)
        col = (xy[..., 0] - self.origin_xy[0]) / self.resolution_m
        row = (xy[..., 1] - self.origin_xy[1]) / self.resolution_m
        return col.astype(np.float32), row.astype(np.float32)

    def material_at(self, xy: NDArray) -> NDArray:
        """Material index (N,) uint8 at global points (N, 2); terrain outside the raster."""
        col, row = self.cell_coords(xy)
        c = np.rint(col).astype(np.int64)
        r = np.rint(row).astype(np.int64)
        h, w = self.material.shape
        inside = (c >= 0) & (c < w) & (r >= 0) & (r < h)
        out = np.full(len(c), TERRAIN, dtype=np.uint8)
        out[inside] = self.material[r[inside], c[inside]]
        return out


class _Painter:
    """Fills metric polygons into the material raster."""

    def __init__(self, origin_xy: NDArray, res: float, shape: tuple[int, int]) -> None:
        self.origin_xy, self.res = origin_xy, res
        self.material = np.full(shape, TERRAIN, dtype=np.uint8)

    def fill(self, polygon_xy: NDArray, material: int) -> None:
        """Fill a polygon (K, 2) given in global metres."""
        px = (polygon_xy - self.origin_xy) / self.res * (1 << _SHIFT)
        cv2.fillPoly(self.material, [np.rint(px).astype(np.int32)], int(material), lineType=cv2.LINE_8, shift=_SHIFT)

    def band(self, net: RoadNetwork, road: str, t0: float, t1: float, d0: float, d1: float, material: int) -> None:
        """Fill the strip between lateral offsets d0 and d1 along a road from parameter t0 to t1."""
        a = net.strip(road, t0, t1, d0).points_xy  # type: ignore[arg-type]
        b = net.strip(road, t0, t1, d1).points_xy  # type: ignore[arg-type]
        self.fill(np.concatenate([a, b[::-1]]), material)

    def line(self, net: RoadNetwork, road: str, t0: float, t1: float, d: float, material: int,
             dash: tuple[float, float] | None = None, width: float = _LINE_M) -> None:
        """A painted line at lateral offset d, solid or dashed (on, off) metres along the road."""
        if dash is None:
            self.band(net, road, t0, t1, d - width / 2, d + width / 2, material)
            return
        on, off = dash
        lo, hi = min(t0, t1), max(t0, t1)
        start = lo
        while start < hi:
            self.band(net, road, start, min(start + on, hi), d - width / 2, d + width / 2, material)
            start += on + off


def build_ground(net: RoadNetwork, rng: np.random.Generator, resolution_m: float = 0.1, margin_m: float = 40.0) -> GroundRaster:
    """Rasterise the network's surfaces and markings and draw a textured colour raster.

    Args:
        net: the road network.
        rng: generator for the texture noise (one draw of H x W values).
        resolution_m: cell size.
        margin_m: terrain margin around the roads.
    """
    c = net.config
    L, C = c.main_half_length_m, c.cross_half_length_m
    outline = np.concatenate([net.strip("main", -L, L, s * (c.kerb_offset_m + c.sidewalk_width_m)).points_xy for s in (-1, 1)]
                             + [net.strip("cross", -C, C, s * 20.0).points_xy for s in (-1, 1)])
    lo = outline.min(axis=0) - margin_m
    hi = outline.max(axis=0) + margin_m
    shape = (int(np.ceil((hi[1] - lo[1]) / resolution_m)), int(np.ceil((hi[0] - lo[0]) / resolution_m)))
    p = _Painter(lo, resolution_m, shape)
    _paint_surfaces(p, net)
    _paint_markings(p, net)
    colour = _colourise(p.material, rng)
    far = cv2.blur(colour, (8, 8))
    return GroundRaster(lo, resolution_m, p.material, colour, far)


def _paint_surfaces(p: _Painter, net: RoadNetwork) -> None:
    c = net.config
    L, C = c.main_half_length_m, c.cross_half_length_m
    kerb, ckerb, sw = c.kerb_offset_m, net.cross_kerb_offset_m, c.sidewalk_width_m
    for s in (-1.0, 1.0):
        p.band(net, "main", -L, L, s * kerb, s * (kerb + sw), SIDEWALK)
        p.band(net, "cross", -C, C, s * ckerb, s * (ckerb + sw), SIDEWALK)
    p.band(net, "main", -L, L, -kerb, kerb, ASPHALT)
    p.band(net, "cross", -C, C, -ckerb, ckerb, ASPHALT)


def _paint_markings(p: _Painter, net: RoadNetwork) -> None:
    c = net.config
    L, C = c.main_half_length_m, c.cross_half_length_m
    mc, cc, w = net.main_cut_m, net.cross_cut_m, c.lane_width_m
    cw = c.carriageway_half_width_m
    arms = (("main", -L, -mc), ("main", mc, L), ("cross", -C, -cc), ("cross", cc, C))
    for road, t0, t1 in arms:
        for s in (-1.0, 1.0):
            p.line(net, road, t0, t1, s * 0.15, MARKING_YELLOW, width=0.12)
            p.line(net, road, t0, t1, s * cw, MARKING)
            for k in range(1, c.lanes_per_direction):
                p.line(net, road, t0, t1, s * k * w, MARKING, dash=(3.0, 6.0))
        near = t1 if abs(t1) < abs(t0) else t0  # the junction end of this arm
        sign = 1.0 if near > 0 else -1.0
        # incoming lanes are on the right of travel toward the junction
        d_in = (0.0, cw) if sign > 0 else (-cw, 0.0)
        p.band(net, road, near + sign * 5.0, near + sign * 5.4, d_in[0], d_in[1], MARKING)
        for k in range(int(2 * cw / 1.0)):
            d = -cw + 0.25 + k * 1.0
            p.band(net, road, near + sign * 1.0, near + sign * 4.0, d, d + 0.5, MARKING)


def _colourise(material: NDArray, rng: np.random.Generator) -> NDArray:
    palette = np.array([m.colour_bgr for m in GROUND_MATERIALS], dtype=np.int16)
    colour = palette[material]
    noise = rng.integers(-9, 10, size=material.shape, dtype=np.int16)
    colour = colour + noise[..., None]
    return np.clip(colour, 0, 255).astype(np.uint8)
