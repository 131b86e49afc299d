"""The scene step (labeling/tracks.py) on scenes whose truth is known exactly.

Each scene is 10 keyframes 0.5 s apart; the ego drives along +x at 5 m/s. Per keyframe the
"fused labels" are the true boxes plus seeded noise (centre, heading, size), as lifting gives
them, and the LiDAR points are drawn on the faces of each object the ego sees at that time.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from cm3d_pipeline.boxes import boxes_table, empty_boxes
from cm3d_pipeline.geometry import make_transform, wrap_angle, yaw_to_quat
from cm3d_pipeline.labeling.config import LabelingConfig
from cm3d_pipeline.labeling.priors import load_shape_priors
from cm3d_pipeline.labeling.tracks import INTERPOLATED, _static_centre, refine_scene

DT_S = 0.5
N = 10
EGO_SPEED = 5.0
PRIORS = load_shape_priors()


def _ego(i: int) -> np.ndarray:
    return make_transform(yaw_to_quat(0.0), [EGO_SPEED * DT_S * i, 0.0, 0.0])


def _truth(obj: dict, i: int) -> dict:
    return {**obj, "x": obj["x"] + obj["vx"] * DT_S * i, "y": obj["y"] + obj["vy"] * DT_S * i}


def _surface(box: dict, ego_xy: np.ndarray, rng: np.random.Generator, n: int = 60) -> np.ndarray:
    """(n, 3) points on the faces of a box the ego sees, plus a little range noise."""
    c, s = np.cos(box["yaw"]), np.sin(box["yaw"])
    local_ego = np.array([[c, s], [-s, c]]) @ (ego_xy - [box["x"], box["y"]])
    half = np.array([box["length"], box["width"]]) / 2
    pts = []
    for axis in (0, 1):
        side = np.sign(local_ego[axis]) or 1.0
        other = rng.uniform(-half[1 - axis], half[1 - axis], n // 2)
        face = np.empty((n // 2, 2))
        face[:, axis], face[:, 1 - axis] = side * half[axis], other
        pts.append(face)
    local = np.concatenate(pts) + rng.normal(0, 0.02, (n - n % 2, 2))
    xy = local @ np.array([[c, s], [-s, c]]) + [box["x"], box["y"]]
    z = rng.uniform(0.3, box["height"], len(xy))
    return np.c_[xy, z]


def _scene(objects: list[dict], seen: dict[str, list[int]] | None = None, *, noise_m: float = 0.4, yaw_noise: float = 0.15,
           seed: int = 0, flip: dict[str, list[int]] | None = None) -> tuple[list[pa.Table], list[int], list[np.ndarray], object]:
    """Noisy per-keyframe labels of `objects` (each seen in the keyframes `seen` lists, default all),
    the keyframe times (ns), ego poses and a point reader."""
    rng = np.random.default_rng(seed)
    frames, points = [], []
    for i in range(N):
        rows, pts = [], [np.c_[rng.uniform(-50, 80, (200, 2)), np.zeros(200)]]  # ground
        for obj in objects:
            truth = _truth(obj, i)
            pts.append(_surface(truth, _ego(i)[:2, 3], rng))
            if seen and i not in seen.get(obj["name"], range(N)):
                continue
            yaw = truth["yaw"] + rng.normal(0, yaw_noise) + (np.pi if flip and i in flip.get(obj["name"], []) else 0.0)
            rows.append({**truth, "x": truth["x"] + rng.normal(0, noise_m), "y": truth["y"] + rng.normal(0, noise_m),
                         "yaw": float(wrap_angle(yaw)), "length": truth["length"] * rng.uniform(0.9, 1.1),
                         "vx": 0.0, "vy": 0.0})
        points.append(np.concatenate(pts))
        frames.append(_table(rows, i) if rows else empty_boxes())
    return frames, [int(i * DT_S * 1e9) for i in range(N)], [_ego(i) for i in range(N)], lambda f: points[f]


def _table(rows: list[dict], frame: int) -> pa.Table:
    cols = {k: [r[k] for r in rows] for k in ("class", "x", "y", "z", "length", "width", "height", "yaw", "vx", "vy", "score")}
    return boxes_table({**cols, "scene": "s", "frame": frame, "timestamp": int(frame * DT_S * 1e9), "source": "cm3d",
                        "heading_source": "lshape", "num_points": 50, "track_id": "", "attribute": ""})


def _car(name: str, x: float, y: float, yaw: float, vx: float = 0.0, vy: float = 0.0, cls: str = "car") -> dict:
    length, width, height = {"car": (4.5, 1.9, 1.6), "barrier": (2.0, 0.5, 1.0)}[cls]
    return {"name": name, "class": cls, "x": x, "y": y, "z": height / 2, "length": length, "width": width,
            "height": height, "yaw": yaw, "vx": vx, "vy": vy, "score": 0.9}


def _refine(frames, times, poses, reader, **overrides):
    cfg = LabelingConfig().with_overrides(**overrides) if overrides else LabelingConfig()
    return refine_scene(frames, times, poses, reader, None, PRIORS, cfg.tracks, cfg.motion, cfg.lift, scene="s",
                        point_motion=False)


def _rows_near(result, x: float, y: float, radius: float = 2.5) -> list[dict]:
    out = []
    for t in result.boxes:
        d = t.to_pydict()
        out += [{k: d[k][r] for k in d} for r in range(t.num_rows) if np.hypot(d["x"][r] - x, d["y"][r] - y) < radius]
    return out


def test_a_moving_car_gets_its_velocity_and_faces_its_motion() -> None:
    mover = _car("mover", 0.0, -3.5, np.pi, vx=-8.0)  # oncoming, 8 m/s
    parked = _car("parked", 20.0, 4.0, 0.0)
    frames, times, poses, reader = _scene([mover, parked])
    result = _refine(frames, times, poses, reader)
    moving = [r for t in result.boxes for r in (t.to_pylist()) if abs(r["y"] + 3.5) < 2.0]
    assert len(moving) == N and len({r["track_id"] for r in moving}) == 1
    velocity_error = np.array([np.hypot(r["vx"] - mover["vx"], r["vy"]) for r in moving])
    assert np.median(velocity_error) < 0.3 and np.all(velocity_error < 1.0), velocity_error  # edges of the track too
    assert all(abs(wrap_angle(r["yaw"] - np.pi)) < np.radians(10) for r in moving)
    assert all(r["heading_source"] == "track_motion" and r["attribute"] == "vehicle.moving" for r in moving)
    still = _rows_near(result, 20.0, 4.0)
    assert len(still) == N and all(r["vx"] == 0.0 and r["vy"] == 0.0 for r in still)


def test_a_parked_car_seen_from_several_keyframes_gets_one_box_on_its_truth() -> None:
    parked = _car("parked", 12.0, 4.0, 0.0)
    frames, times, poses, reader = _scene([parked], noise_m=0.5, yaw_noise=0.12, flip={"parked": [1, 4, 7]})
    result = _refine(frames, times, poses, reader)
    boxes = _rows_near(result, 12.0, 4.0)
    assert len(boxes) == N
    assert len({(r["x"], r["y"], r["yaw"]) for r in boxes}) == 1  # one box, written to every keyframe
    box = boxes[0]
    assert np.hypot(box["x"] - 12.0, box["y"] - 4.0) < 0.3, box
    assert abs(wrap_angle(box["yaw"] - 0.0)) < np.radians(10), box  # faces the way the ego drives past it
    assert box["heading_source"] == "track_static_fit"
    before = np.median([np.hypot(t.column("x")[0].as_py() - 12.0, t.column("y")[0].as_py() - 4.0) for t in frames])
    print(f"parked car: per-keyframe centre error {before:.2f} m -> one box {np.hypot(box['x'] - 12, box['y'] - 4):.2f} m")


def test_parked_cars_in_a_row_seen_in_turn_do_not_become_a_fast_track() -> None:
    a, b = _car("a", 10.0, 4.0, 0.0), _car("b", 15.5, 4.0, 0.0)
    frames, times, poses, reader = _scene([a, b], seen={"a": [0, 2, 4, 6, 8], "b": [1, 3, 5, 7, 9]}, noise_m=0.2)
    result = _refine(frames, times, poses, reader)
    rows = [r for t in result.boxes for r in t.to_pylist() if r["source"] != INTERPOLATED]
    assert rows and all(r["vx"] == 0.0 and r["vy"] == 0.0 for r in rows)
    assert min(abs(r["x"] - 10.0) for r in rows) < 0.6 and min(abs(r["x"] - 15.5) for r in rows) < 0.6


def test_a_row_of_parked_cars_passed_by_the_ego_stays_parked_car_by_car() -> None:
    """The ego sees three of a row of parked cars 6.4 m apart at a time, the window moving along.
    A minimum-cost assignment would chain each track onto the next car (one 12.8 m/s "track" per
    keyframe); nearest-first matching keeps each car on its own track. No point reader: nothing
    but the boxes says whether a place was vacated."""
    cars = [_car(f"c{k}", 10.0 + 6.4 * k, 4.0, 0.0) for k in range(N + 2)]
    seen = {f"c{k}": [f for f in range(N) if k - 2 <= f <= k] for k in range(N + 2)}
    frames, times, poses, _ = _scene(cars, seen=seen, noise_m=0.2)
    result = _refine(frames, times, poses, None)
    rows = [r for t in result.boxes for r in t.to_pylist()]
    assert rows and all(r["vx"] == 0.0 and r["vy"] == 0.0 for r in rows)
    for k in range(2, N):  # every car seen three times is one track
        assert len({r["track_id"] for r in _rows_near(result, 10.0 + 6.4 * k, 4.0, radius=1.5)}) == 1, k


def test_a_track_that_steps_once_onto_a_neighbour_does_not_move() -> None:
    """Two bicycles 2.5 m apart in a rack: the first seen in keyframes 0-4, the second in 5-9.
    The track steps once, which a line through its centres reads as 0.5 m/s over 4.5 s."""
    a, b = _car("a", 20.0, 4.0, 0.0, cls="barrier"), _car("b", 22.5, 4.0, 0.0, cls="barrier")
    a, b = ({**bike, "class": "bicycle", "length": 1.7, "width": 0.6} for bike in (a, b))
    frames, times, poses, _ = _scene([a, b], seen={"a": [0, 1, 2, 3, 4], "b": [5, 6, 7, 8, 9]}, noise_m=0.1)
    result = _refine(frames, times, poses, None)
    rows = [r for t in result.boxes for r in t.to_pylist()]
    assert len(rows) == N and len({r["track_id"] for r in rows}) == 1  # one track, as matching gives it
    assert all(r["vx"] == 0.0 and r["vy"] == 0.0 for r in rows)


def test_a_static_fit_pulled_outside_its_boxes_spread_gives_way_to_their_median() -> None:
    """The pooled points' fit stands where it lies within the spread of the track's own boxes (their
    median distance to their median); pulled farther (by a neighbour's or an occluder's points) the
    boxes' median stands instead; boxes that agree to a few centimetres still allow 0.25 m."""
    rng = np.random.default_rng(3)
    centres = np.array([12.0, 4.0]) + rng.normal(0, 0.5, (9, 2))
    median = np.median(centres, axis=0)
    spread = np.median(np.linalg.norm(centres - median, axis=1))
    near = median + [0.8 * spread, 0.0]
    assert np.array_equal(_static_centre(centres, near), near)
    assert np.array_equal(_static_centre(centres, median + [1.2 * spread, 0.0]), median)
    tight = np.array([[12.0, 4.0], [12.02, 4.0], [12.0, 4.01]])
    assert np.array_equal(_static_centre(tight, np.array([12.2, 4.0])), np.array([12.2, 4.0]))
    assert np.array_equal(_static_centre(tight, np.array([12.4, 4.0])), np.median(tight, axis=0))


def test_persistence_fills_a_gap_and_drops_a_lone_low_score_box() -> None:
    car = _car("car", 12.0, 4.0, 0.0)
    ghost = {**_car("ghost", 30.0, -8.0, 0.0, cls="barrier"), "score": 0.1}
    frames, times, poses, reader = _scene([car, ghost], seen={"car": [0, 1, 2, 4, 5, 6, 7, 8, 9], "ghost": [3]})
    result = _refine(frames, times, poses, reader)
    assert result.stats["interpolated_boxes"] >= 1 and result.stats["dropped_single_low_score"] == 1
    filled = [r for r in result.boxes[3].to_pylist() if r["source"] == INTERPOLATED]
    assert len(filled) == 1 and filled[0]["frame"] == 3 and filled[0]["timestamp"] == times[3]
    assert not _rows_near(result, 30.0, -8.0)
    off = _refine(frames, times, poses, reader, **{"tracks.persistence": False})
    assert not [r for r in off.boxes[3].to_pylist() if r["class"] == "car"] and _rows_near(off, 30.0, -8.0)


def test_switched_off_the_labels_pass_through_and_every_box_gets_a_track_id_when_on() -> None:
    frames, times, poses, reader = _scene([_car("car", 12.0, 4.0, 0.0), _car("b", -5.0, -4.0, 0.0, cls="barrier")])
    off = _refine(frames, times, poses, reader, **{"tracks.enabled": False})
    assert all(a.equals(b) for a, b in zip(off.boxes, frames))
    on = _refine(frames, times, poses, reader)
    ids = [r["track_id"] for t in on.boxes for r in t.to_pylist()]
    assert ids and all(i.startswith("s-") for i in ids) and len(set(ids)) == 2


@pytest.mark.parametrize("field,value", [("tracks.max_gap_keyframes", -1), ("tracks.min_single_score", 2.0),
                                         ("tracks.max_distance_m", {"car": 0.0})])
def test_bad_track_settings_name_the_field(field: str, value: object) -> None:
    from cm3d_pipeline.labeling.config import LabelingConfigError

    with pytest.raises(LabelingConfigError, match=field.replace(".", r"\.")):
        LabelingConfig().with_overrides(**{field: value})


def test_an_object_seen_in_many_keyframes_outranks_one_seen_once() -> None:
    car = _car("car", 12.0, 4.0, 0.0)  # score 0.9, seen in every keyframe
    once = {**_car("once", 30.0, -8.0, 0.0), "score": 0.9}
    frames, times, poses, reader = _scene([car, once], seen={"once": [3]})
    result = _refine(frames, times, poses, reader)
    kept, lone = _rows_near(result, 12.0, 4.0), _rows_near(result, 30.0, -8.0)
    assert {round(r["score"], 6) for r in kept} == {round(0.9 * N / (N + 1), 6)}
    assert [round(r["score"], 6) for r in lone] == [0.45]  # 0.9 * 1 / 2: above min_single_score, so kept
    off = _refine(frames, times, poses, reader, **{"tracks.track_score": False})
    assert {r["score"] for r in _rows_near(off, 12.0, 4.0)} == {0.9}
    single = refine_scene(frames[:1], times[:1], poses[:1], reader, None, PRIORS, LabelingConfig().tracks,
                          LabelingConfig().motion, LabelingConfig().lift, scene="s", point_motion=False)
    assert set(single.boxes[0].column("score").to_pylist()) == {0.9}  # one keyframe: no evidence either way
