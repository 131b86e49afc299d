"""The lane graph: continuity, travel direction, right-hand traffic, connectors at the junction."""

from __future__ import annotations

import numpy as np
import pytest

from cm3d_pipeline.geometry import wrap_angle
from cm3d_pipeline.synth.config import RoadConfig
from cm3d_pipeline.synth.roads import build_network


@pytest.fixture(scope="module")
def network():
    return build_network(RoadConfig(), np.random.default_rng(4))


def test_lanes_and_connectors_form_a_connected_graph(network) -> None:
    kinds = [lane.kind for lane in network.lanes.values()]
    assert kinds.count("lane") == 4 * 2 * 2  # 4 arms x (in + out) x 2 lanes
    assert kinds.count("lane_connector") == 4 * (2 + 1 + 1)  # straight from both lanes, one right and one left turn
    for lane in network.lanes.values():
        for succ in lane.successors:
            gap = np.linalg.norm(lane.path.points_xy[-1] - network.lanes[succ].path.points_xy[0])
            assert gap < 1e-6, f"{lane.lane_id} -> {succ} jumps {gap} m"
            turn = wrap_angle(network.lanes[succ].path.headings[0] - lane.path.headings[-1])
            assert abs(turn) < np.radians(3), f"{lane.lane_id} -> {succ} kinks by {np.degrees(turn):.1f} deg"
        if lane.direction == "in":
            assert lane.successors, f"{lane.lane_id} leads nowhere"


def test_lane_points_are_dense_and_ordered_along_travel(network) -> None:
    for lane in network.lanes.values():
        steps = np.linalg.norm(np.diff(lane.path.points_xy, axis=0), axis=1)
        assert steps.max() <= 0.5 + 1e-6 and steps.min() > 0.05
        centre = network.junction_xy
        d_start, d_end = (np.linalg.norm(lane.path.points_xy[i] - centre) for i in (0, -1))
        if lane.direction == "in":
            assert d_end < d_start
        elif lane.direction == "out":
            assert d_end > d_start


def test_traffic_drives_on_the_right(network) -> None:
    for lane in network.lanes_where(direction="in"):
        # the centre line of the road is to the left of an incoming lane: the opposite lanes
        opposite = network.lanes[f"lane-{lane.arm}-out{lane.index}"]
        mid = lane.path.points_xy[len(lane.path.points_xy) // 2]
        _, lateral = lane.path.project(opposite.path.points_xy[len(opposite.path.points_xy) // 2][None])
        assert lateral[0] > 0, f"{opposite.lane_id} is not on the left of {lane.lane_id}"
        assert np.linalg.norm(mid - network.junction_xy) > network.main_cut_m - 1


def test_records_are_written_with_z_zero(network) -> None:
    records = network.lane_records()
    assert {r.kind for r in records} == {"lane", "lane_connector"}
    assert all(r.points_xyz.shape[1] == 3 and np.all(r.points_xyz[:, 2] == 0) for r in records)
