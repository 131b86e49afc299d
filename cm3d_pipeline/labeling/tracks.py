"""Labels that use the whole scene: tracks across keyframes, one box per static object, persistence.

A keyframe alone sees a parked car from one side and a moving car at one instant. A scene sees
the parked car from many viewpoints and the moving car for seconds. This step (the last one of
fused_pseudo_labels, settings `tracks.*`) takes every keyframe's fused labels of a scene and:

1. **associates** them into tracks, keyframe by keyframe, as CenterPoint's tracker does on
   nuScenes keyframes: each track's centre is predicted at the keyframe's time with its
   velocity, and boxes are matched to tracks of the same class nearest first (greedy, as
   CenterPoint's tracker) on BEV centre distance within the class's distance;
2. gives **moving tracks** a velocity per box (a linear fit of the track's centres within a time
   window) and, for classes that move along their heading, the heading of their motion;
3. fits **one box per static track** in the global frame: the LiDAR points of every keyframe
   inside the track's boxes (world frame, ground left out) are pooled, the L-shape fit of their
   union gives the axes, each side is the longer of the pooled extent and the class prior, and
   the box is placed against the faces the ego saw, unless that lands outside the spread of the
   track's own boxes (the points took in a neighbour or an occluder): then their median. A
   static vehicle faces the map lane, else the nearest observed traffic (the scene's moving
   tracks and the ego's own path), else the way most of its boxes faced;
4. **persistence**: a low-score track seen once is dropped, a short gap inside a track is
   filled by interpolation.

Class-agnostic LiDAR-only labels ("object", keyframes without images) are left as they are.

No Dagster here: the asset passes the keyframes' boxes, times, ego poses and a point reader.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from cm3d_pipeline.boxes import BOX_SCHEMA, boxes_table, empty_boxes, points_in_boxes
from cm3d_pipeline.classes import AGNOSTIC_CLASS
from cm3d_pipeline.errors import SensorLogError
from cm3d_pipeline.geometry import transform_points, wrap_angle
from cm3d_pipeline.labeling.accumulate import sweeps_accumulated
from cm3d_pipeline.labeling.config import LANE_HEADING_CLASSES, LabelingConfig, LiftConfig, MotionConfig, TrackConfig
from cm3d_pipeline.labeling.lanes import LaneIndex
from cm3d_pipeline.labeling.lifting import box_attribute
from cm3d_pipeline.labeling.priors import ShapePriors
from cm3d_pipeline.labeling.shape_fit import anchored_centre, facing, lshape_axes

if TYPE_CHECKING:
    from cm3d_pipeline.sensors.reader import SceneLog

INTERPOLATED = "track_interpolated"
VEHICLES = ("car", "truck", "bus", "trailer", "construction_vehicle")
_MIN_FIT_POINTS = 10
_ABOVE_GROUND_M = 0.2  # pooled points this close to a box's bottom are ground, not object
_MIN_SPREAD_M = 0.25  # a static track's boxes that agree closer than this still allow its pooled fit to move it this far
_MAX_EXTENT_OVER_PRIOR = 1.6  # a pooled extent beyond this times the prior is a neighbour, not the object

PointReader = Callable[[int], NDArray]
"""Keyframe index -> (N, 3) LiDAR points of that keyframe in the global frame."""


@dataclass
class Track:
    """One object across the scene's keyframes: (keyframe, row) of each of its boxes, in time order."""

    id: int
    cls: str
    frames: list[int] = field(default_factory=list)
    rows: list[int] = field(default_factory=list)
    xy: list[NDArray] = field(default_factory=list)
    times_s: list[float] = field(default_factory=list)
    far: list[bool] = field(default_factory=list)  # linked to the box before only through the wide gate
    box_velocity: NDArray = field(default_factory=lambda: np.zeros(2))

    def add(self, frame: int, row: int, xy: NDArray, t: float, far: bool = False) -> None:
        self.frames.append(frame)
        self.rows.append(row)
        self.xy.append(np.asarray(xy, dtype=np.float64))
        self.times_s.append(t)
        self.far.append(far)

    def velocity(self) -> NDArray:
        """The velocity used to predict the next centre: a line through the last (up to) four
        centres, else the first box's own."""
        t = np.asarray(self.times_s[-4:])
        if len(t) >= 2 and np.ptp(t) > 0:
            return _line_fit(t, np.asarray(self.xy[-4:]))[1]
        return self.box_velocity


@dataclass(frozen=True)
class SceneLabels:
    """The refined labels of every keyframe of a scene, and what the step did (for metadata)."""

    boxes: list[pa.Table]
    stats: Counter


def associate(frames: Sequence[pa.Table], times_s: Sequence[float], config: TrackConfig, motion: MotionConfig) -> list[Track]:
    """Tracks over the keyframes' boxes (BOX_SCHEMA, global frame) at times_s (seconds), in keyframe order."""
    tracks: list[Track] = []
    for f, (boxes, t) in enumerate(zip(frames, times_s)):
        if boxes.num_rows == 0:
            continue
        cols = boxes.select(["class", "x", "y", "score", "vx", "vy"]).to_pydict()
        xy = np.c_[cols["x"], cols["y"]]
        classes = np.array(cols["class"])
        live = [k for k in tracks if f - k.frames[-1] - 1 <= config.max_gap_keyframes]
        matched: set[int] = set()
        for cls in set(cols["class"]):
            rows = np.flatnonzero(classes == cls)
            candidates = [k for k in live if k.cls == cls]
            if candidates:
                for r, k, far in _match(xy[rows], candidates, t, config, motion):
                    k.add(f, int(rows[r]), xy[rows[r]], t, far)
                    matched.add(int(rows[r]))
        for r in range(boxes.num_rows):
            if r not in matched:
                track = Track(len(tracks), str(classes[r]), box_velocity=np.nan_to_num(np.array([cols["vx"][r], cols["vy"][r]])))
                track.add(f, r, xy[r], t)
                tracks.append(track)
    return tracks


def _match(xy: NDArray, tracks: list[Track], t: float, config: TrackConfig,
           motion: MotionConfig) -> list[tuple[int, Track, bool]]:
    """Nearest-first matching of boxes to tracks on the distance to each track's predicted centre, gated.

    The gate is the class's distance; a track seen once (its speed unknown) may also reach as far
    as its class moves in the time since (the wide gate, flagged: such a link counts only when a
    third box confirms the motion, see `refine_scene`).
    """
    predicted = np.array([k.xy[-1] + (k.velocity() if k.cls in motion.max_speed_mps else 0.0) * (t - k.times_s[-1])
                          for k in tracks])  # cones and barriers never move
    distance = np.linalg.norm(xy[:, None, :] - predicted[None], axis=2)
    near = np.empty(len(tracks))
    gate = np.empty(len(tracks))
    for j, k in enumerate(tracks):
        dt = t - k.times_s[-1]
        near[j] = config.max_distance_m.get(k.cls, 2.0) * (1 + max(0.0, dt - 0.5))
        gate[j] = max(near[j], motion.max_speed_mps.get(k.cls, 0.0) * dt if len(k.xy) == 1 else 0.0)
    return [(i, tracks[j], bool(distance[i, j] > near[j])) for i, j in _greedy_pairs(distance, gate)]


def _greedy_pairs(distance: NDArray, gate: NDArray) -> list[tuple[int, int]]:
    """(box, track) pairs, nearest first, each box and track at most once, each within its track's gate.

    Not Hungarian: a minimum-cost assignment first maximises the number of pairs, so in a row of
    parked cars 6 m apart it gives up a 0 m pair to chain every car onto its neighbour through the
    wide gate (one fast "track"); nearest-first keeps the 0 m pairs, as CenterPoint's tracker does.
    """
    rows, cols = np.nonzero(distance <= gate[None])
    order = np.argsort(distance[rows, cols], kind="stable")
    used_rows: set[int] = set()
    used_cols: set[int] = set()
    pairs = []
    for i, j in zip(rows[order].tolist(), cols[order].tolist()):
        if i not in used_rows and j not in used_cols:
            used_rows.add(i)
            used_cols.add(j)
            pairs.append((i, j))
    return pairs


def refine_scene(frames: Sequence[pa.Table], timestamps_ns: Sequence[int], ego_poses: Sequence[NDArray],
                 points_global: PointReader | None, lanes: LaneIndex | None, priors: ShapePriors,
                 config: TrackConfig, motion: MotionConfig, lift: LiftConfig, *, point_motion: bool = True,
                 scene: str = "") -> SceneLabels:
    """The scene's labels after tracking, static boxes and persistence (see module docstring).

    Args:
        frames: each keyframe's fused labels (BOX_SCHEMA, global frame), keyframe order; an
            empty table for a keyframe without labels.
        timestamps_ns: each keyframe's LiDAR time (ns).
        ego_poses: each keyframe's (4, 4) T_global_from_ego.
        points_global: reads a keyframe's LiDAR points in the global frame (static boxes); None
            fits static boxes from the boxes alone.
        lanes: the scene's map lanes (None or empty without a map).
        priors: the class size priors.
        config, motion, lift: the settings (`motion.min_speed_mps`, `motion.max_speed_mps`,
            `motion.along_heading_classes`, `lift.lane_max_distance_m`, `lift.lane_agreement_deg`).
        point_motion: whether the boxes' own vx, vy come from point motion (per-object motion
            over accumulated sweeps); False decides moving tracks by their centres alone.
        scene: the scene name (track ids read "<scene>-<n>").

    Returns:
        SceneLabels with one BOX_SCHEMA table per keyframe.
    """
    stats: Counter = Counter()
    if not config.enabled or not any(t.num_rows for t in frames):
        return SceneLabels([t for t in frames], stats)
    cols = [t.to_pydict() for t in frames]
    times_s = [1e-9 * (t - timestamps_ns[0]) for t in timestamps_ns]
    cache: dict[int, NDArray] = {}

    def frame_points(f: int) -> NDArray:
        if f not in cache:
            cache[f] = np.asarray(points_global(f), dtype=np.float64)[:, :3] if points_global else np.zeros((0, 3))
        return cache[f]

    evidence = _Evidence(frames, cols, frame_points if points_global else None, config, motion, point_motion)
    tracks = associate(frames, times_s, config, motion)
    moving = {k.id: evidence.moving(k) for k in tracks}
    tracks, moving = _split_unconfirmed(tracks, moving, evidence)
    stats["tracks"] = len(tracks)
    flow = _traffic_flow(tracks, moving, ego_poses, motion) if config.static_boxes and config.traffic_facing else None
    out: list[list[tuple[float, dict]]] = [[] for _ in frames]
    for k in tracks:
        boxes = [{key: cols[f][key][r] for key in cols[f]} for f, r in zip(k.frames, k.rows)]
        cls = k.cls
        if config.persistence and len(frames) > 1 and len(boxes) == 1 and boxes[0]["score"] < config.min_single_score:
            stats["dropped_single_low_score"] += 1
            continue
        for b in boxes:
            b["track_id"] = f"{scene}-{k.id}" if scene else str(k.id)
        if config.track_score and len(frames) > 1:
            _score_by_track(boxes, len(k.frames))
        if cls == AGNOSTIC_CLASS:  # LiDAR-only, class-agnostic labels have no prior to fit: left as they are
            for f, r, b in zip(k.frames, k.rows, boxes):
                out[f].append((r, b))
            continue
        if moving[k.id]:
            stats["moving_tracks"] += 1
            _moving_boxes(k, boxes, cls, config, motion)
        elif _own_motion_moving(boxes, motion):
            stats["tracks_moving_by_own_points"] += 1  # unsure by centres, sure by points: the boxes keep their motion
        else:
            for b in boxes:
                b["vx"], b["vy"] = 0.0, 0.0
                b["attribute"] = box_attribute(cls, False)
            if config.static_boxes and len(boxes) >= 2:
                inliers = _consistent_boxes(boxes, priors, cls)
                if len(inliers) >= 2:
                    stats["static_boxes"] += 1
                    _one_static_box([k.frames[i] for i in inliers], [boxes[i] for i in inliers], cls, frame_points,
                                    ego_poses, lanes, flow, priors, config, lift, stats)
        if config.persistence:
            boxes, frames_of = _fill_gaps(k, boxes, times_s, timestamps_ns, stats)
        else:
            frames_of = list(k.frames)
        for f, r, b in zip(frames_of, _rows_of(k, frames_of), boxes):
            out[f].append((r, b))
    tables = []
    for f, rows in enumerate(out):
        if not rows:
            tables.append(empty_boxes())
            continue
        rows.sort(key=lambda rb: rb[0])  # the keyframe's own order, interpolated boxes last
        tables.append(boxes_table({name: [b[name] for _, b in rows] for name in BOX_SCHEMA.names}))
    return SceneLabels(tables, stats)


def _score_by_track(boxes: list[dict], seen: int) -> None:
    """Scale each box's score by seen / (seen + 1), `seen` the keyframes its track was observed in:
    an object found again and again ranks above one found once (in place)."""
    factor = seen / (seen + 1.0)
    for b in boxes:
        b["score"] = float(b["score"]) * factor


def _rows_of(k: Track, frames_of: list[int]) -> list[float]:
    """The keyframe row of each output box of a track; an interpolated box sorts after the keyframe's own."""
    row = dict(zip(k.frames, k.rows))
    return [row.get(f, np.inf) for f in frames_of]


def _line_fit(t: NDArray, xy: NDArray) -> tuple[NDArray, NDArray]:
    """Least-squares centre (at mean t) and velocity of (M, 2) centres at times t (M >= 2, t not all equal)."""
    tc = t - t.mean()
    v = (tc[:, None] * (xy - xy.mean(axis=0))).sum(axis=0) / (tc ** 2).sum()
    return xy.mean(axis=0), v


_MIN_VELOCITY_CENTRES = 4  # a box's velocity fit takes at least this many of its track's centres (the nearest in time)


def _robust_velocity(t: NDArray, xy: NDArray) -> NDArray:
    """Theil-Sen velocity of (M, 2) centres at times t: the median over pairs of their slopes, so
    that one misplaced centre in the window does not bend the fit (least squares for M = 2)."""
    i, j = np.triu_indices(len(t), k=1)
    dt = t[j] - t[i]
    ok = dt > 0
    if not ok.any():
        return np.zeros(2)
    return np.median((xy[j[ok]] - xy[i[ok]]) / dt[ok, None], axis=0)


def _split_unconfirmed(tracks: list[Track], moving: dict[int, bool], evidence: "_Evidence") -> tuple[list[Track], dict[int, bool]]:
    """A track that does not move cannot have needed the wide gate: it is split at such links
    (two parked cars 8 m apart seen one keyframe each are two objects, not one fast one)."""
    out: list[Track] = []
    for k in tracks:
        if moving[k.id] or not any(k.far):
            out.append(k)
            continue
        piece: Track | None = None
        for i in range(len(k.frames)):
            if piece is None or k.far[i]:
                piece = Track(-1, k.cls, box_velocity=k.box_velocity)
                out.append(piece)
            piece.add(k.frames[i], k.rows[i], k.xy[i], k.times_s[i])
    renumbered = {}
    for n, k in enumerate(out):
        renumbered[n] = moving.get(k.id, False) if k.id >= 0 else evidence.moving(k)
        k.id = n
    return out, renumbered


_VACATED_RATIO = 0.3  # a box's place holds under this share of its points a keyframe later: the object left
_MIN_OCCUPANCY_POINTS = 5


class _Evidence:
    """Whether a track moves, from its centres and the LiDAR points (or the boxes' own point motion).

    Centres alone make parked cars in a row into one fast track (each keyframe's box a little off,
    the prediction stepping to the next car). So a track whose centres move (fitted speed at least
    `motion.min_speed_mps`, travel over the track at least its length and `tracks.min_travel_m`)
    must also have left its places: the points inside each box, a keyframe later, fall under
    _VACATED_RATIO of what they were (a parked car's place stays full). Without a point reader the
    boxes' own point motion (per-object motion) must agree in direction at least once.
    """

    def __init__(self, frames: Sequence[pa.Table], cols: list[dict], frame_points: Callable[[int], NDArray] | None,
                 config: TrackConfig, motion: MotionConfig, point_motion: bool) -> None:
        self.frames, self.cols, self.frame_points = frames, cols, frame_points
        self.config, self.motion, self.point_motion = config, motion, point_motion

    def _box(self, f: int, r: int) -> dict:
        return {key: self.cols[f][key][r] for key in ("x", "y", "z", "length", "width", "height", "yaw", "vx", "vy")}

    def moving(self, k: Track) -> bool:
        if k.cls not in self.motion.max_speed_mps:
            return False  # cones and barriers never move
        boxes = [self._box(f, r) for f, r in zip(k.frames, k.rows)]
        own = np.array([[b["vx"] or 0.0, b["vy"] or 0.0] for b in boxes])
        own_moving = _moves(own, self.motion)
        t = np.asarray(k.times_s)
        if len(t) < 2 or np.ptp(t) <= 0:
            return bool(own_moving.any())  # seen once: its own motion says
        xy = np.asarray(k.xy)
        _, v = _line_fit(t, xy)
        speed = float(np.hypot(*v))
        length = float(np.median([b["length"] for b in boxes]))
        if speed < self.motion.min_speed_mps or speed * float(np.ptp(t)) < max(self.config.min_travel_m, length):
            return False
        if _median_step_speed(t, xy, v) < self.motion.min_speed_mps:
            return False  # it jumped once (onto a neighbour) and otherwise stood still
        agrees = own_moving & _agrees(own, v)
        if len(t) == 2:  # two boxes are two objects as often as one moving: both must move by their own points
            return bool(agrees.all())
        if self.frame_points is not None:
            return self._vacated(k, boxes)
        return bool(agrees.any()) if self.point_motion else True

    def _vacated(self, k: Track, boxes: list[dict]) -> bool:
        """Whether most of the track's boxes are empty of points by the time the track has moved
        on by a box length (no evidence either way counts as left)."""
        xy = np.asarray(k.xy)
        votes = []
        for i in range(len(boxes) - 1):
            later = np.flatnonzero(np.linalg.norm(xy[i + 1:] - xy[i], axis=1) >= boxes[i]["length"])
            if not len(later):
                continue
            before = len(_points_in_box(self.frame_points(k.frames[i]), boxes[i], 0.0))
            if before < _MIN_OCCUPANCY_POINTS:
                continue
            after = len(_points_in_box(self.frame_points(k.frames[i + 1 + int(later[0])]), boxes[i], 0.0))
            votes.append(after < _VACATED_RATIO * before)
        return not votes or 2 * sum(votes) >= len(votes)


def _median_step_speed(t: NDArray, xy: NDArray, v: NDArray) -> float:
    """The median over consecutive boxes of their step along the fitted velocity v, per second.

    A mover steps every keyframe; a track that stood on one bicycle of a rack and then on its
    neighbour 3 m away has one long step among short ones, which a line through its centres
    (or the median of all pairs' slopes) reads as motion at 2 m/s.
    """
    direction = v / max(float(np.hypot(*v)), 1e-9)
    dt = np.diff(t)
    ok = dt > 0
    return float(np.median((np.diff(xy, axis=0)[ok] @ direction) / dt[ok])) if ok.any() else 0.0


def _moves(velocity: NDArray, motion: MotionConfig) -> NDArray:
    """Whether each (..., 2) velocity is at least `motion.min_speed_mps` (and not zero)."""
    v = np.asarray(velocity, dtype=np.float64)
    return np.hypot(v[..., 0], v[..., 1]) >= max(motion.min_speed_mps, 1e-9)


def _agrees(own: NDArray, v: NDArray) -> NDArray:
    """Whether each (..., 2) box velocity runs within 45 degrees of the track's velocity v."""
    own = np.asarray(own, dtype=np.float64)
    return own @ v >= np.cos(np.radians(45.0)) * np.hypot(own[..., 0], own[..., 1]) * np.hypot(*v)


def _own_motion_moving(boxes: list[dict], motion: MotionConfig) -> bool:
    """Whether most of a track's boxes move by their own points (per-object motion)."""
    own = _moves(np.array([[b["vx"] or 0.0, b["vy"] or 0.0] for b in boxes]), motion)
    return 2 * int(own.sum()) > len(own)


def _moving_boxes(k: Track, boxes: list[dict], cls: str, config: TrackConfig, motion: MotionConfig) -> None:
    """Velocity of each box: its own point motion where that agrees with the track (within 45
    degrees: sweeps 50 ms apart measure it better than centres 0.5 s apart), else the linear fit
    of the track's centres within the time window (Theil-Sen: robust to one misplaced centre);
    the heading along it."""
    t, xy = np.asarray(k.times_s), np.asarray(k.xy)
    for i, b in enumerate(boxes):
        near = np.abs(t - t[i]) <= config.velocity_window_s
        near[np.argsort(np.abs(t - t[i]), kind="stable")[:_MIN_VELOCITY_CENTRES]] = True  # track ends: one-sided, so wider
        own = np.array([b["vx"] or 0.0, b["vy"] or 0.0], dtype=np.float64)
        if near.sum() >= 2 and np.ptp(t[near]) > 0:
            v = track_v = _robust_velocity(t[near], xy[near])
            if _moves(own, motion) and _agrees(own, v):
                v = own
        else:
            v = track_v = own
        b["vx"], b["vy"] = float(v[0]), float(v[1])
        moving = float(np.hypot(*v)) >= motion.min_speed_mps
        b["attribute"] = box_attribute(cls, moving)
        if moving and (cls in motion.along_heading_classes or cls == "pedestrian"):
            b["yaw"] = float(np.arctan2(track_v[1], track_v[0]))  # the centres' fit over the window: the track's direction
            b["heading_source"] = "track_motion"


def _traffic_flow(tracks: list[Track], moving: dict[int, bool], ego_poses: Sequence[NDArray], motion: MotionConfig) -> NDArray:
    """(M, 3) x, y, yaw of where traffic was seen going: the ego's path and every moving track's centres."""
    rows = [(T[0, 3], T[1, 3], np.arctan2(T[1, 0], T[0, 0])) for T in ego_poses]
    for k in tracks:
        if moving[k.id] and k.cls in motion.along_heading_classes and len(k.xy) >= 2:
            xy, t = np.asarray(k.xy), np.asarray(k.times_s)
            _, v = _line_fit(t, xy)
            rows += [(x, y, np.arctan2(v[1], v[0])) for x, y in xy]
    return np.asarray(rows, dtype=np.float64).reshape(-1, 3)


def _consistent_boxes(boxes: list[dict], priors: ShapePriors, cls: str) -> list[int]:
    """The boxes of a static track whose centres lie within half the class's length of their median:
    one object's boxes do; a neighbour the track stepped onto does not, and keeps its own box."""
    centres = np.array([[b["x"], b["y"]] for b in boxes])
    half = (priors.lwh([cls])[0, 0] if cls in priors.wlh_m else float(np.median([b["length"] for b in boxes]))) / 2
    d = np.linalg.norm(centres - np.median(centres, axis=0), axis=1)
    return [i for i in range(len(boxes)) if d[i] <= half]


def _one_static_box(frames_seen: list[int], boxes: list[dict], cls: str, frame_points: Callable[[int], NDArray],
                    ego_poses: Sequence[NDArray], lanes: LaneIndex | None, flow: NDArray | None, priors: ShapePriors,
                    config: TrackConfig, lift: LiftConfig, stats: Counter) -> None:
    """Replace a static track's boxes (seen in keyframes `frames_seen`) by one box fitted to all of them (in place)."""
    lwh = np.array([[b["length"], b["width"], b["height"]] for b in boxes])
    centres = np.array([[b["x"], b["y"], b["z"]] for b in boxes])
    yaws = np.array([b["yaw"] for b in boxes])
    pooled = [_points_in_box(frame_points(f), b, config.point_margin_m) for f, b in zip(frames_seen, boxes)]
    xy = np.concatenate([p[:, :2] for p in pooled]) if pooled else np.zeros((0, 2))
    prior = priors.lwh([cls])[0] if cls in priors.wlh_m else np.median(lwh, axis=0)
    bottom = float(np.median(centres[:, 2] - lwh[:, 2] / 2))
    height = float(np.median(lwh[:, 2]))
    reference = _reference_yaw(boxes, yaws, centres, cls, lanes, flow, lift, stats)
    if len(xy) >= _MIN_FIT_POINTS:
        fit = lshape_axes(xy)
        axes = [fit.yaw_rad, fit.yaw_rad + np.pi / 2]
        long_first = fit.extents_m[0] >= fit.extents_m[1]
        if float(np.hypot(*np.ptp(xy, axis=0))) < 1.2 * min(prior[0], prior[1]):  # a few points: the boxes' axis
            axis = float(np.median(wrap_angle(2 * yaws)) / 2)
        else:
            axis = axes[0] if long_first else axes[1]
        yaw = float(facing(axis, reference)) if prior[0] >= prior[1] else float(facing(axis + np.pi / 2, reference))
        c, s = np.cos(yaw), np.sin(yaw)
        local = (xy - xy.mean(axis=0)) @ np.array([[c, s], [-s, c]]).T
        extent = np.quantile(local, 0.98, axis=0) - np.quantile(local, 0.02, axis=0)
        size = np.where(extent <= prior[:2] * _MAX_EXTENT_OVER_PRIOR, np.maximum(extent, prior[:2]), prior[:2])
        fitted = anchored_centre(xy, yaw, float(size[0]), float(size[1]), _closest_ego(ego_poses, frames_seen, xy.mean(axis=0)))
        centre_xy = _static_centre(centres[:, :2], fitted)
        source = "track_static_fit"
    else:
        yaw = float(facing(float(np.median(wrap_angle(2 * yaws)) / 2), reference))
        size = np.median(lwh[:, :2], axis=0)
        centre_xy = np.median(centres[:, :2], axis=0)
        source = "track_static_median"
    for b in boxes:
        b.update(x=float(centre_xy[0]), y=float(centre_xy[1]), z=bottom + height / 2, length=float(size[0]),
                 width=float(size[1]), height=height, yaw=yaw, heading_source=source)
        b["num_points"] = max(int(b["num_points"]), len(xy))


def _static_centre(centres: NDArray, fitted: NDArray) -> NDArray:
    """The centre of a static object: the pooled points' fit where it lies within the spread of its
    boxes' own centres (median distance to their median, at least _MIN_SPREAD_M), else that median.

    The pooled fit is the precise one when the points are the object's (0.08 m on a parked car
    whose keyframe boxes scatter by 0.8 m); when they take in a neighbour or an occluder it lands
    outside the boxes' spread, and the median of the boxes, each placed against the faces its own
    keyframe saw, is the better guess (on scene-0523's static tracks the mean error of the two
    rules together is 0.83 m, of the fit alone 0.92 m, of the median alone 0.87 m).
    """
    median = np.median(centres, axis=0)
    spread = float(np.median(np.linalg.norm(centres - median, axis=1)))
    return fitted if np.linalg.norm(fitted - median) <= max(spread, _MIN_SPREAD_M) else median


def _points_in_box(points: NDArray, box: dict, margin: float) -> NDArray:
    """Points (N, 3) inside a box grown by margin (sides and top), from _ABOVE_GROUND_M above its bottom."""
    bottom = box["z"] - box["height"] / 2
    lo, hi = bottom + _ABOVE_GROUND_M, bottom + box["height"] + margin
    inside = points_in_boxes(points, [box["x"], box["y"], (lo + hi) / 2],
                             [box["length"] + 2 * margin, box["width"] + 2 * margin, hi - lo], [box["yaw"]])
    return points[inside[0]]


def _closest_ego(ego_poses: Sequence[NDArray], frames: list[int], xy: NDArray) -> NDArray:
    """The ego's position, among the keyframes the track was seen in, closest to xy."""
    ego = np.array([ego_poses[f][:2, 3] for f in frames])
    return ego[int(np.argmin(np.linalg.norm(ego - xy, axis=1)))]


def _reference_yaw(boxes: list[dict], yaws: NDArray, centres: NDArray, cls: str, lanes: LaneIndex | None,
                   flow: NDArray | None, lift: LiftConfig, stats: Counter) -> float:
    """Which way a static object faces: its map lane, else the nearest traffic along its axis, else its boxes' majority."""
    axis = float(np.median(wrap_angle(2 * yaws)) / 2)
    centre = np.median(centres[:, :2], axis=0)
    if lanes is not None and len(lanes) and cls in LANE_HEADING_CLASSES:
        q = lanes.query(centre[None])
        if q.distance_m[0] <= lift.lane_max_distance_m:
            stats["static_facing_lane"] += 1
            return float(q.yaw_rad[0])
    if flow is not None and len(flow) and cls in VEHICLES:
        d = np.linalg.norm(flow[:, :2] - centre, axis=1)
        along = np.abs(wrap_angle(2 * (flow[:, 2] - axis))) / 2 <= np.radians(lift.lane_agreement_deg)
        ok = np.flatnonzero(along & (d <= lift.lane_max_distance_m))
        if len(ok):
            stats["static_facing_traffic"] += 1
            return float(flow[ok[np.argmin(d[ok])], 2])
    votes = np.cos(yaws - axis)  # > 0: the box faced along the axis
    return axis if votes.sum() >= 0 else axis + np.pi


def _fill_gaps(k: Track, boxes: list[dict], times_s: Sequence[float], timestamps_ns: Sequence[int],
               stats: Counter) -> tuple[list[dict], list[int]]:
    """The track's boxes with each gap inside it filled by interpolating its neighbours."""
    out_boxes, out_frames = [], []
    for i, (f, b) in enumerate(zip(k.frames, boxes)):
        if i:
            prev_f, prev = k.frames[i - 1], boxes[i - 1]
            for g in range(prev_f + 1, f):
                w = (times_s[g] - times_s[prev_f]) / (times_s[f] - times_s[prev_f])
                filled = dict(prev)
                for key in ("x", "y", "z", "length", "width", "height", "vx", "vy"):
                    filled[key] = float((1 - w) * prev[key] + w * b[key])
                filled["yaw"] = float(prev["yaw"] + w * wrap_angle(b["yaw"] - prev["yaw"]))
                filled.update(frame=g, timestamp=int(timestamps_ns[g]), score=min(prev["score"], b["score"]),
                              source=INTERPOLATED, num_points=0)
                out_boxes.append(filled)
                out_frames.append(g)
                stats["interpolated_boxes"] += 1
        out_boxes.append(b)
        out_frames.append(f)
    return out_boxes, out_frames



def refine_log_scene(log: "SceneLog", frames: Sequence[pa.Table], config: LabelingConfig, priors: ShapePriors,
                     lanes: LaneIndex | None, damaged: frozenset[int] | set[int] = frozenset()) -> SceneLabels:
    """`refine_scene` over a whole log: its keyframes' times, ego poses and LiDAR points read from it.

    `frames` holds every keyframe's fused labels in keyframe order (empty tables where none);
    `damaged` keyframes (failed alone upstream) lend no points.
    """
    refs = log.info.keyframes
    if len(frames) != len(refs):
        raise ValueError(f"scene {log.scene}: {len(frames)} label tables for {len(refs)} keyframes")

    def points(index: int) -> NDArray:
        if index in damaged:
            return np.zeros((0, 3))
        sweep = log.sweeps(index, 1)[0]
        return transform_points(sweep.T_global_from_ego @ log.T_ego_from_lidar, sweep.points[:, :3])

    poses = _keyframe_poses(log, len(refs), damaged)
    return refine_scene(frames, [r.lidar_timestamp_ns for r in refs], poses, points, lanes, priors, config.tracks,
                        config.motion, config.lift, scene=log.scene,
                        point_motion=config.motion.enabled and sweeps_accumulated(log, config.sweeps) > 1)


def _keyframe_poses(log: "SceneLog", count: int, damaged: frozenset[int] | set[int]) -> list[NDArray]:
    """Every keyframe's ego pose; a damaged keyframe whose pose cannot be read takes the nearest
    readable keyframe's (it has no labels or points, only a place in the scene's time line)."""
    poses: dict[int, NDArray] = {}
    for index in range(count):
        try:
            poses[index] = log.keyframe_poses(index)[0]
        except SensorLogError:
            if index not in damaged:
                raise
    if not poses:
        raise SensorLogError(log.path, "no keyframe has a readable ego pose")
    return [poses.get(i, poses[min(poses, key=lambda k: abs(k - i))]) for i in range(count)]
