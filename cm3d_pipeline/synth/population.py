"""Who is where: the ego's route and the scene's objects, placed plausibly on the road network.

Scenario (right-hand traffic): the main road has a green light, the crossing road a red one.
The ego drives toward (and often through) the junction on the main road. Cars, trucks, a bus
and a truck with a trailer drive along main-road lanes and connectors; more wait at the
crossing road's stop lines (vehicle.stopped); cars and motorcycles are parked in the kerb-side
parking strips (vehicle.parked / cycle.without_rider); a road-works zone (construction
vehicle, barriers, cones) closes part of a parking strip and the edge of the outer lane;
cyclists ride at the right edge of the outer lane; pedestrians walk or stand on the sidewalks
and cross the crossing road on its zebra crossings; parked bicycles stand on the sidewalks.
"""

from __future__ import annotations

import numpy as np

from cm3d_pipeline.synth.config import SynthConfig
from cm3d_pipeline.synth.placement import Placer
from cm3d_pipeline.synth.polyline import Polyline
from cm3d_pipeline.synth.roads import RoadNetwork
from cm3d_pipeline.synth.world import Motion

Candidate = tuple[str, Motion, tuple[float, float, float], str]
_QUEUE_FRONT_M = 5.8  # the first queued vehicle stops this far before the end of its lane (stop line)
LATERAL_ACCEL_MPS2 = 3.0  # comfortable cornering: speeds are capped so that v^2 * curvature stays below this


def comfortable_speed(path: Polyline, s0: float, speed: float, duration_s: float) -> float:
    """`speed`, lowered so that the part of `path` driven in `duration_s` is taken at <= LATERAL_ACCEL_MPS2."""
    s = np.linspace(s0, s0 + speed * duration_s + 1.0, 64)
    _, _, yaw = path.pose_at(s)
    curvature = np.abs(np.diff(yaw)) / np.maximum(np.diff(s), 1e-9)
    k_max = float(curvature.max()) if len(curvature) else 0.0
    return speed if k_max < 1e-6 else min(speed, float(np.sqrt(LATERAL_ACCEL_MPS2 / k_max)))


def choose_ego(net: RoadNetwork, config: SynthConfig, rng: np.random.Generator) -> Motion:
    """The ego's motion: an incoming main-road lane, 8-45 m before the junction, 4-9 m/s."""
    arm = ("m0", "m1")[int(rng.integers(2))]
    lane = net.lanes[f"lane-{arm}-in{int(rng.integers(config.road.lanes_per_direction))}"]
    s0 = max(lane.path.length - float(rng.uniform(8.0, 45.0)), 0.0)
    speed = float(rng.uniform(4.0, 9.0))
    accel = float(rng.uniform(-0.5, 0.8))
    T = config.timing.duration_s
    path = net.route(lane.lane_id, rng, s0 + speed * T + 0.5 * max(accel, 0.0) * T * T + 30.0)
    top = comfortable_speed(path, s0, speed + max(accel, 0.0) * T, T)
    if top < speed + max(accel, 0.0) * T:  # a turn ahead: take it at a steady, comfortable speed
        speed, accel = top, 0.0
    return Motion(path, s0, speed, accel)


def populate(p: Placer, net: RoadNetwork) -> None:
    """Place every object group of the scenario, in priority order (rarest classes first)."""
    pop = p.pop
    _road_works(p, net)
    heavy = ["truck"] * pop.trucks + ["bus"] * pop.buses
    queued = [cls for cls in heavy if p.rng.uniform() < 0.4]
    moving_heavy = _remaining(heavy, queued)
    for _ in range(pop.trailers):
        p.try_place_group("truck with trailer", lambda: _truck_and_trailer(p, net))
    _queues(p, net, ["car"] * pop.stopped_cars + queued)
    for cls in moving_heavy + ["car"] * pop.moving_cars:
        p.try_place(f"moving {cls}", lambda cls=cls: _on_main_lane(p, net, cls, "vehicle.moving"))
    for _ in range(pop.parked_cars):
        p.try_place("parked car", lambda: _parked(p, net, "car", "vehicle.parked"))
    for cls, n in (("motorcycle", pop.motorcycles), ("bicycle", pop.bicycles)):
        for _ in range(n):
            if p.rng.uniform() < pop.ridden_fraction:
                p.try_place(f"ridden {cls}", lambda cls=cls: _ridden(p, net, cls))
            elif cls == "motorcycle":
                p.try_place("parked motorcycle", lambda: _parked(p, net, "motorcycle", "cycle.without_rider", rider=False))
            else:
                p.try_place("parked bicycle", lambda: _parked_bicycle(p, net))
    for _ in range(pop.pedestrians):
        walking = p.rng.uniform() < pop.walking_fraction
        crossing = walking and p.rng.uniform() < 0.25
        p.try_place("pedestrian", lambda w=walking, c=crossing: _pedestrian(p, net, w, c))


def _remaining(items: list[str], taken: list[str]) -> list[str]:
    rest = list(items)
    for item in taken:
        rest.remove(item)
    return rest


def _main_lanes(net: RoadNetwork, index: int | None = None) -> list[str]:
    return [i.lane_id for i in net.lanes.values() if i.kind == "lane" and i.arm in ("m0", "m1")
            and (index is None or i.index == index)]


def _on_main_lane(p: Placer, net: RoadNetwork, cls: str, attribute: str, lateral_m: float = 0.0,
                  index: int | None = None, rider: bool | None = None) -> Candidate | None:
    """A vehicle driving along a main-road lane (and on through the junction)."""
    lanes = _main_lanes(net, index)
    lane_id = lanes[int(p.rng.integers(len(lanes)))]
    first = net.lanes[lane_id].path
    route = net.route(lane_id, p.rng, first.length + 80.0)
    s0 = p.pick(p.near_ego(route, 0.0, first.length))
    if s0 is None:
        return None
    size = p.size(cls, rider)
    path = route.offset(lateral_m + float(p.rng.normal(0.0, p.pop.lateral_noise_m)))
    speed = comfortable_speed(path, s0, p.speed(cls), p.config.timing.duration_s)
    return cls, Motion(path, s0, speed, 0.0, p.heading_noise()), size, attribute


def _truck_and_trailer(p: Placer, net: RoadNetwork) -> list[Candidate] | None:
    """A truck pulling a trailer: same path and speed, the trailer 0.6 m behind the truck."""
    truck = _on_main_lane(p, net, "truck", "vehicle.moving")
    if truck is None:
        return None
    _, motion, size, _ = truck
    trailer_size = p.size("trailer")
    gap = size[0] / 2 + 0.6 + trailer_size[0] / 2
    speed = min(motion.speed_mps, 9.0)
    front = Motion(motion.path, motion.s0_m, speed, 0.0, motion.yaw_offset_rad)
    back = Motion(motion.path, motion.s0_m - gap, speed, 0.0, motion.yaw_offset_rad)
    return [("truck", front, size, "vehicle.moving"), ("trailer", back, trailer_size, "vehicle.moving")]


def _queues(p: Placer, net: RoadNetwork, classes: list[str]) -> None:
    """Vehicles waiting at the crossing road's stop lines, bumper to bumper (1.5-3 m gaps)."""
    lanes = [i for i in net.lanes.values() if i.kind == "lane" and i.arm in ("c0", "c1") and i.direction == "in"]
    fill = {i.lane_id: _QUEUE_FRONT_M for i in lanes}
    for cls in classes:
        for _ in range(4):
            lane = lanes[int(p.rng.integers(len(lanes)))]
            size = p.size(cls)
            s = lane.path.length - fill[lane.lane_id] - size[0] / 2
            path = lane.path.offset(float(p.rng.normal(0.0, p.pop.lateral_noise_m)))
            motion = Motion(path, s, 0.0, 0.0, p.heading_noise())
            if p.fits(motion, size):
                p.add(cls, motion, size, "vehicle.stopped")
                fill[lane.lane_id] += size[0] + float(p.rng.uniform(1.5, 3.0))
                break


def _parked(p: Placer, net: RoadNetwork, cls: str, attribute: str, rider: bool | None = None) -> Candidate | None:
    """A vehicle parked in a kerb-side parking strip, facing the adjacent traffic's direction."""
    strips = net.parking_strips()
    strip = strips[int(p.rng.integers(len(strips)))]
    s0 = p.pick(p.near_ego(strip))
    if s0 is None:
        return None
    path = strip.offset(float(p.rng.uniform(-0.2, 0.1)))
    return cls, Motion(path, s0, 0.0, 0.0, p.heading_noise()), p.size(cls, rider), attribute


def _ridden(p: Placer, net: RoadNetwork, cls: str) -> Candidate | None:
    """A ridden two-wheeler: motorcycles in a lane, bicycles at the right edge of the outer lane."""
    if cls == "motorcycle":
        return _on_main_lane(p, net, cls, "cycle.with_rider", rider=True)
    edge = -(net.config.lane_width_m / 2 - 0.6)
    return _on_main_lane(p, net, cls, "cycle.with_rider", lateral_m=edge, index=net.config.lanes_per_direction - 1,
                         rider=True)


def _sidewalk(p: Placer, net: RoadNetwork) -> tuple[Polyline, float]:
    walks = net.sidewalks()
    return walks[int(p.rng.integers(len(walks)))]


def _parked_bicycle(p: Placer, net: RoadNetwork) -> Candidate | None:
    """A bicycle standing on a sidewalk, along it or across it."""
    walk, half = _sidewalk(p, net)
    s0 = p.pick(p.near_ego(walk))
    if s0 is None:
        return None
    path = walk.offset(float(p.rng.uniform(-(half - 1.0), half - 1.0)))
    yaw = float(p.rng.choice([0.0, np.pi / 2, np.pi, -np.pi / 2])) + p.heading_noise()
    return "bicycle", Motion(path, s0, 0.0, 0.0, yaw), p.size("bicycle", rider=False), "cycle.without_rider"


def _pedestrian(p: Placer, net: RoadNetwork, walking: bool, crossing: bool) -> Candidate | None:
    """A pedestrian on a sidewalk (walking along it or standing) or walking over a zebra crossing."""
    size = p.size("pedestrian")
    if crossing:
        path = _zebra_path(p, net)
        s0 = float(p.rng.uniform(0.5, path.length * 0.6))
    else:
        walk, half = _sidewalk(p, net)
        if p.rng.uniform() < 0.5:
            walk = walk.reversed()
        path = walk.offset(float(p.rng.uniform(-(half - 0.5), half - 0.5)))
        picked = p.pick(p.near_ego(path))
        if picked is None:
            return None
        s0 = picked
    if not walking:
        yaw = float(p.rng.uniform(-np.pi, np.pi))
        return "pedestrian", Motion(path, s0, 0.0, 0.0, yaw), size, "pedestrian.standing"
    return "pedestrian", Motion(path, s0, p.speed("pedestrian"), 0.0, p.heading_noise()), size, "pedestrian.moving"


def _zebra_path(p: Placer, net: RoadNetwork) -> Polyline:
    v = (net.cross_cut_m + 2.5) * (1.0 if p.rng.uniform() < 0.5 else -1.0)
    reach = net.cross_kerb_offset_m + 1.0
    d = np.linspace(-reach, reach, 25)
    pts = np.concatenate([net.cross_point(np.array([v]), float(di)) for di in d])
    path = Polyline(pts)
    return path.reversed() if p.rng.uniform() < 0.5 else path


def _road_works(p: Placer, net: RoadNetwork) -> None:
    """Cones, barriers and a construction vehicle closing a stretch of parking strip and lane edge."""
    pop = p.pop
    if pop.traffic_cones + pop.barriers + pop.construction_vehicles == 0:
        return
    placed = p.try_place_group("road works", lambda: _works_zone(p, net))
    if not placed:  # a crowded scene: place what fits one by one
        for member in _works_zone(p, net) or []:
            if p.fits(member[1], member[2]):
                p.add(*member)


def _works_zone(p: Placer, net: RoadNetwork) -> list[Candidate] | None:
    pop = p.pop
    strips = net.parking_strips()
    strip = strips[int(p.rng.integers(len(strips)))]
    start = p.pick(p.near_ego(strip, 0.0, strip.length - 40.0))
    if start is None:
        return None
    line = strip.offset(net.config.parking_width_m / 2 + 0.45)  # closes the edge of the outer lane
    out: list[Candidate] = []
    s = start
    n_up = (pop.traffic_cones + 1) // 2
    for i in range(pop.traffic_cones):
        if i == n_up:  # barriers (and the machine beside them) between the two groups of cones
            s = _barrier_row(p, net, strip, line, s, out)
        out.append(("traffic_cone", Motion(line, s, 0.0, 0.0, float(p.rng.uniform(-np.pi, np.pi))), p.size("traffic_cone"), ""))
        s += float(p.rng.uniform(2.0, 3.0))
    if n_up >= pop.traffic_cones:
        _barrier_row(p, net, strip, line, s, out)
    return out


def _barrier_row(p: Placer, net: RoadNetwork, strip: Polyline, line: Polyline, s: float, out: list[Candidate]) -> float:
    """Append barriers end to end along `line` from `s`, then the construction vehicle(s) in the strip.

    Returns the arc length where the zone continues (the second group of cones).
    """
    pop = p.pop
    for _ in range(pop.barriers):
        size = p.size("barrier")
        flip = np.pi if p.rng.uniform() < 0.5 else 0.0  # a barrier's yaw is defined only up to 180 degrees
        s += size[0] / 2
        out.append(("barrier", Motion(line, s, 0.0, 0.0, flip + p.heading_noise()), size, ""))
        s += size[0] / 2 + float(p.rng.uniform(0.4, 0.8))
    for _ in range(pop.construction_vehicles):
        size = p.size("construction_vehicle")
        s += size[0] / 2 + 0.5
        out.append(("construction_vehicle", Motion(strip, s, 0.0, 0.0, p.heading_noise()), size, "vehicle.parked"))
        s += size[0] / 2 + 1.0
    return s
