"""The road network: a curved two-way main road, a straight crossing road, a junction with connectors.

Geometry (global frame, metres): the main road's centreline passes through the junction centre
`junction_xy` with heading `main_heading_rad` there and constant curvature; it is parametrised
by u in [-main_half_length, +main_half_length] (u = 0 at the junction). The crossing road is
straight, through the junction centre, heading main_heading + 90 degrees, parametrised by v.
Traffic drives on the right: lanes of the +u (+v) direction lie to the right of the centreline.

The four arms are "m0" (u < 0), "m1" (u > 0), "c0" (v < 0), "c1" (v > 0). A lane is cut where
the junction begins; `lane-<arm>-in<k>` drives toward the junction, `lane-<arm>-out<k>` away
from it (k = 0 is the lane next to the centreline). Connectors `conn-<arm><k>-<arm><k>` join
an incoming lane to an outgoing one: straight on from every lane, right turns from the outer
lane, left turns from the inner lane. All points have z = 0 (flat ground).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.errors import Cm3dError
from cm3d_pipeline.geometry import wrap_angle
from cm3d_pipeline.sensors.records import Lane, LaneKind
from cm3d_pipeline.synth.config import RoadConfig
from cm3d_pipeline.synth.polyline import Polyline, arc, concatenate, cubic_bezier

ARMS = ("m0", "m1", "c0", "c1")
CROSS_SHOULDER_M = 1.0  # asphalt between the crossing road's outer lane and its kerb


@dataclass(frozen=True)
class LaneInfo:
    """One lane or lane connector of the network with its topology.

    Attributes:
        lane_id: unique id (see the module docstring for the naming rule).
        kind: "lane" or "lane_connector".
        path: centreline, ordered along the travel direction.
        arm: the arm a lane lies on ("" for connectors).
        direction: "in" (toward the junction), "out", or "" for connectors.
        index: lane number counted from the centreline (0 = inner); -1 for connectors.
        successors: ids of the lanes a vehicle may continue on.
    """

    lane_id: str
    kind: LaneKind
    path: Polyline
    arm: str
    direction: Literal["in", "out", ""]
    index: int
    successors: tuple[str, ...]


@dataclass(frozen=True)
class RoadNetwork:
    """The road layout, its lanes and the strips (parking, sidewalks) objects are placed on."""

    config: RoadConfig
    junction_xy: NDArray
    main_heading_rad: float
    curvature_per_m: float
    lanes: dict[str, LaneInfo]

    # -- centrelines --------------------------------------------------------------------------
    def main_point(self, u: NDArray, lateral_m: float = 0.0) -> NDArray:
        """Points (N, 2) on the main road at parameters u, offset `lateral_m` to the left of +u."""
        u = np.atleast_1d(np.asarray(u, dtype=np.float64))
        base = arc(self.junction_xy, self.main_heading_rad, self.curvature_per_m, u)
        th = self.main_heading_rad + self.curvature_per_m * u
        return base + lateral_m * np.stack([-np.sin(th), np.cos(th)], axis=1)

    def cross_point(self, v: NDArray, lateral_m: float = 0.0) -> NDArray:
        """Points (N, 2) on the crossing road at parameters v, offset to the left of +v."""
        v = np.atleast_1d(np.asarray(v, dtype=np.float64))
        phi = self.main_heading_rad + np.pi / 2
        d = np.array([np.cos(phi), np.sin(phi)])
        n = np.array([-np.sin(phi), np.cos(phi)])
        return self.junction_xy + v[:, None] * d + lateral_m * n

    def strip(self, road: Literal["main", "cross"], t0: float, t1: float, lateral_m: float) -> Polyline:
        """A path along a road from parameter t0 to t1 (either order) at a lateral offset.

        Vertices are evenly spaced in arc length, at most `lane_point_spacing_m` apart.
        """
        spacing = self.config.lane_point_spacing_m
        n = max(2, int(np.ceil(4 * abs(t1 - t0) / spacing)) + 1)  # dense, then even arc-length spacing
        t = np.linspace(t0, t1, n)
        pts = self.main_point(t, lateral_m) if road == "main" else self.cross_point(t, lateral_m)
        return Polyline(pts).resampled(spacing)

    # -- extents ------------------------------------------------------------------------------
    @property
    def cross_kerb_offset_m(self) -> float:
        """Lateral offset of the crossing road's kerb from its centreline."""
        return self.config.carriageway_half_width_m + CROSS_SHOULDER_M

    @property
    def main_cut_m(self) -> float:
        """|u| at which main-road lanes end and the junction begins."""
        return self.cross_kerb_offset_m + 2.0

    @property
    def cross_cut_m(self) -> float:
        """|v| at which crossing-road lanes end and the junction begins."""
        return self.config.carriageway_half_width_m + 3.0

    def parking_strips(self) -> list[Polyline]:
        """Kerb-side parking strip centrelines of the main road, oriented along the adjacent traffic.

        The adjacent carriageway is to the left of each returned path.
        """
        c = self.config
        d = c.carriageway_half_width_m + c.parking_width_m / 2
        gap = self.main_cut_m + 12.0
        L = c.main_half_length_m
        return [self.strip("main", -L, -gap, -d), self.strip("main", gap, L, -d),
                self.strip("main", L, gap, d), self.strip("main", -gap, -L, d)]

    def sidewalks(self) -> list[tuple[Polyline, float]]:
        """Sidewalk centrelines with their half widths; the road is on the left or right of each."""
        c = self.config
        main_d = c.kerb_offset_m + c.sidewalk_width_m / 2
        cross_d = self.cross_kerb_offset_m + c.sidewalk_width_m / 2
        main_gap = self.cross_kerb_offset_m + c.sidewalk_width_m
        cross_gap = c.kerb_offset_m + c.sidewalk_width_m
        L, C = c.main_half_length_m, c.cross_half_length_m
        half = c.sidewalk_width_m / 2
        out = []
        for side in (-1.0, 1.0):
            out += [(self.strip("main", -L, -main_gap, side * main_d), half), (self.strip("main", main_gap, L, side * main_d), half)]
            out += [(self.strip("cross", -C, -cross_gap, side * cross_d), half), (self.strip("cross", cross_gap, C, side * cross_d), half)]
        return out

    # -- lanes --------------------------------------------------------------------------------
    def lane_records(self) -> list[Lane]:
        """The lanes and connectors as sensor-log `Lane` records (z = 0), in a stable order."""
        out = []
        for info in self.lanes.values():
            pts = info.path.points_xy
            out.append(Lane(info.lane_id, info.kind, np.concatenate([pts, np.zeros((len(pts), 1))], axis=1)))
        return out

    def lane_poses(self) -> tuple[NDArray, NDArray]:
        """All lane vertices (P, 2) and their headings (P,) in [-pi, pi), for nearest-lane queries."""
        xy = np.concatenate([i.path.points_xy for i in self.lanes.values()])
        yaw = np.concatenate([i.path.headings for i in self.lanes.values()])
        return xy, np.asarray(wrap_angle(yaw))

    def route(self, lane_id: str, rng: np.random.Generator, min_length_m: float) -> Polyline:
        """A path starting with `lane_id` and continuing through random successors.

        Where the network ends, the last lane is extended straight (Polyline extrapolates).
        """
        parts = [self.lanes[lane_id].path]
        total = parts[0].length
        current = lane_id
        while total < min_length_m and self.lanes[current].successors:
            options = self.lanes[current].successors
            current = options[int(rng.integers(len(options)))]
            parts.append(self.lanes[current].path)
            total += parts[-1].length
        return concatenate(parts)

    def lanes_where(self, *, arm: str | None = None, direction: str | None = None, kind: str = "lane") -> list[LaneInfo]:
        """Lanes filtered by arm, direction and kind, in id order."""
        return [i for i in self.lanes.values() if i.kind == kind and (arm is None or i.arm == arm)
                and (direction is None or i.direction == direction)]


def build_network(config: RoadConfig, rng: np.random.Generator) -> RoadNetwork:
    """Draw a road network: junction position and heading, main-road curvature, then the lanes.

    Args:
        config: the road layout knobs.
        rng: the scene's generator (three draws).
    """
    junction_xy = rng.uniform(300.0, 1700.0, size=2)
    heading = float(rng.uniform(-np.pi, np.pi))
    curvature = float(rng.uniform(-1.0, 1.0) * config.max_curvature_per_m)
    skeleton = RoadNetwork(config, junction_xy, heading, curvature, {})
    paths = _lane_paths(skeleton)
    connectors = _connectors(paths, config)
    lanes: dict[str, LaneInfo] = {}
    for lane_id, (path, arm, direction, index) in paths.items():
        succ = tuple(cid for cid, (_, src, _) in connectors.items() if src == lane_id)
        lanes[lane_id] = LaneInfo(lane_id, "lane", path, arm, direction, index, succ)
    for cid, (path, _, dst) in connectors.items():
        lanes[cid] = LaneInfo(cid, "lane_connector", path, "", "", -1, (dst,))
    return RoadNetwork(config, junction_xy, heading, curvature, lanes)


def _lane_paths(net: RoadNetwork) -> dict[str, tuple[Polyline, str, Literal["in", "out"], int]]:
    c = net.config
    L, C = c.main_half_length_m, c.cross_half_length_m
    mc, cc = net.main_cut_m, net.cross_cut_m
    out: dict[str, tuple[Polyline, str, Literal["in", "out"], int]] = {}
    for k in range(c.lanes_per_direction):
        d = (k + 0.5) * c.lane_width_m
        # +u / +v traffic is on the right (negative lateral offset); -u / -v on the left.
        out[f"lane-m0-in{k}"] = (net.strip("main", -L, -mc, -d), "m0", "in", k)
        out[f"lane-m1-out{k}"] = (net.strip("main", mc, L, -d), "m1", "out", k)
        out[f"lane-m1-in{k}"] = (net.strip("main", L, mc, d), "m1", "in", k)
        out[f"lane-m0-out{k}"] = (net.strip("main", -mc, -L, d), "m0", "out", k)
        out[f"lane-c0-in{k}"] = (net.strip("cross", -C, -cc, -d), "c0", "in", k)
        out[f"lane-c1-out{k}"] = (net.strip("cross", cc, C, -d), "c1", "out", k)
        out[f"lane-c1-in{k}"] = (net.strip("cross", C, cc, d), "c1", "in", k)
        out[f"lane-c0-out{k}"] = (net.strip("cross", -cc, -C, d), "c0", "out", k)
    return dict(sorted(out.items()))


def _connectors(paths: dict[str, tuple[Polyline, str, str, int]], config: RoadConfig) -> dict[str, tuple[Polyline, str, str]]:
    """Connectors id -> (path, incoming lane id, outgoing lane id)."""
    outer = config.lanes_per_direction - 1
    incoming = {lid: v for lid, v in paths.items() if v[2] == "in"}
    outgoing = {lid: v for lid, v in paths.items() if v[2] == "out"}
    out: dict[str, tuple[Polyline, str, str]] = {}
    for in_id, (in_path, in_arm, _, k_in) in incoming.items():
        p0, h0 = in_path.points_xy[-1], float(in_path.headings[-1])
        for out_id, (out_path, out_arm, _, k_out) in outgoing.items():
            if out_arm == in_arm:
                continue
            p3, h3 = out_path.points_xy[0], float(out_path.headings[0])
            turn = float(wrap_angle(h3 - h0))
            straight = abs(turn) < np.pi / 4
            wanted = (straight and k_out == k_in) or (turn < -np.pi / 4 and k_in == outer and k_out == outer) or (
                turn > np.pi / 4 and k_in == 0 and k_out == 0)
            if not wanted:
                continue
            chord = float(np.linalg.norm(p3 - p0))
            a = chord / 3 if straight else 0.39 * chord
            t0, t3 = np.array([np.cos(h0), np.sin(h0)]), np.array([np.cos(h3), np.sin(h3)])
            path = cubic_bezier(p0, p0 + a * t0, p3 - a * t3, p3, config.lane_point_spacing_m)
            out[f"conn-{in_arm}.{k_in}-{out_arm}.{k_out}"] = (path, in_id, out_id)
    if not out:
        raise Cm3dError("road network: no lane connectors were built (check lanes_per_direction)")
    return dict(sorted(out.items()))
