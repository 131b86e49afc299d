"""A tiny nuScenes-format dataroot written from scratch, with the answers the importer must give.

Two scenes in one log (location singapore-onenorth). Scene "scene-0001": 3 samples at 2 Hz and
LIDAR_TOP sweeps at 20 Hz (21 sweeps), 6 cameras with 64x36 JPEGs at keyframes, a car moving at
2 m/s along global +x, a standing pedestrian and an animal (no detection class). Scene
"scene-0002": 2 samples, no annotations. The ego drives at 5 m/s with a 1-degree roll, so frame
mistakes show. Each keyframe sweep holds POINTS_PER_BOX points strictly inside every box (boxes
are upright in the global frame, as nuScenes boxes are) and background points far from all
boxes, so `num_lidar_pts` is known exactly. The optional map expansion has a straight lane, a
left-turn connector after it and a lane 2 km away (outside any crop).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from cm3d_pipeline.geometry import invert_transform, make_transform, matrix_to_quat, transform_points, yaw_to_quat

VERSION = "v1.0-mini"
LOCATION = "singapore-onenorth"
CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT")
T0_US = 1_532_402_927_000_000
SWEEP_US = 50_000
SAMPLE_EVERY = 10  # sweeps per sample (2 Hz)
POINTS_PER_BOX = {"car": 40, "ped": 12, "animal": 5}
EGO_SPEED = 5.0
EGO_YAW = 0.3
CAR_SPEED = 2.0
IMAGE_W, IMAGE_H = 64, 36
K = [[40.0, 0.0, 32.0], [0.0, 40.0, 18.0], [0.0, 0.0, 1.0]]
T_EGO_FROM_LIDAR = make_transform(yaw_to_quat(-np.pi / 2), [0.94, 0.0, 1.84])
LANE_START = (510.0, 1506.0, EGO_YAW)
LANE_LENGTH = 30.0
CONNECTOR_RADIUS = 10.0


@dataclass
class TinyNuScenes:
    """Where the dataroot is and what an importer must read from it."""

    dataroot: Path
    sample_tokens: dict[str, list[str]] = field(default_factory=dict)  # scene -> tokens
    lidar_times_ns: dict[str, list[int]] = field(default_factory=dict)  # scene -> all sweep times
    ego_poses: dict[int, np.ndarray] = field(default_factory=dict)  # timestamp ns -> T_global_from_ego
    num_lidar_pts: dict[str, int] = field(default_factory=dict)  # class -> points in each box
    lidar_files: list[Path] = field(default_factory=list)


def ego_pose(t_us: int) -> np.ndarray:
    """T_global_from_ego at a time: straight drive along EGO_YAW with a 1-degree roll."""
    s = (t_us - T0_US) * 1e-6 * EGO_SPEED
    roll = np.radians(1.0)
    R_roll = np.array([[1, 0, 0], [0, np.cos(roll), -np.sin(roll)], [0, np.sin(roll), np.cos(roll)]])
    R = make_transform(yaw_to_quat(EGO_YAW), np.zeros(3))[:3, :3] @ R_roll
    return make_transform(R, [500.0 + s * np.cos(EGO_YAW), 1500.0 + s * np.sin(EGO_YAW), 0.0])


def camera_extrinsic(i: int) -> np.ndarray:
    """T_ego_from_camera of camera i: looking along ego yaw i * 60 degrees, 1.5 m up."""
    R0 = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=float)
    Rz = make_transform(yaw_to_quat(-i * np.pi / 3), np.zeros(3))[:3, :3]
    return make_transform(Rz @ R0, [1.0, 0.0, 1.5])


def boxes_at(t_us: int) -> dict[str, tuple[np.ndarray, np.ndarray, float]]:
    """Global (centre, [w, l, h], yaw) of each object at a sample time."""
    dt = (t_us - T0_US) * 1e-6
    ego0 = ego_pose(T0_US)[:3, 3]
    return {
        "car": (ego0 + [15.0 + CAR_SPEED * dt, 4.0, 0.9], np.array([1.9, 4.5, 1.6]), 0.0),
        "ped": (ego0 + [6.0, -8.0, 0.9], np.array([0.6, 0.7, 1.8]), 1.0),
        "animal": (ego0 + [-10.0, 6.0, 0.4], np.array([0.5, 0.9, 0.8]), 0.0),
    }


def write_tiny_nuscenes(root: Path, *, with_map: bool = True, seed: int = 0) -> TinyNuScenes:
    """Write the dataroot under `root` and return the expectations (see module docstring)."""
    rng = np.random.default_rng(seed)
    tiny = TinyNuScenes(dataroot=root)
    t: dict[str, list] = {name: [] for name in ("category", "attribute", "visibility", "instance", "sensor",
                                                "calibrated_sensor", "ego_pose", "log", "scene", "sample",
                                                "sample_data", "sample_annotation", "map")}
    _static_tables(t, root)
    _scene(t, tiny, rng, "scene-0001", n_samples=3, annotated=True, t_start_us=T0_US)
    _scene(t, tiny, rng, "scene-0002", n_samples=2, annotated=False, t_start_us=T0_US + 60_000_000)
    (root / VERSION).mkdir(parents=True, exist_ok=True)
    for name, records in t.items():
        (root / VERSION / f"{name}.json").write_text(json.dumps(records))
    if with_map:
        write_expansion(root)
    return tiny


def _static_tables(t: dict[str, list], root: Path) -> None:
    t["category"] += [{"token": f"cat-{n}", "name": n, "description": ""} for n in
                      ("vehicle.car", "human.pedestrian.adult", "animal")]
    t["attribute"] += [{"token": f"attr-{n}", "name": n, "description": ""} for n in
                       ("vehicle.moving", "pedestrian.standing")]
    t["visibility"].append({"token": "4", "level": "v80-100", "description": ""})
    t["log"].append({"token": "log-0", "logfile": "n000-tiny", "vehicle": "n000", "date_captured": "2018-07-24",
                     "location": LOCATION})
    mask = root / "maps" / "tiny_mask.png"
    mask.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(mask), np.full((4, 4), 255, np.uint8))
    t["map"].append({"token": "map-0", "log_tokens": ["log-0"], "category": "semantic_prior",
                     "filename": "maps/tiny_mask.png"})
    t["sensor"].append({"token": "sensor-LIDAR_TOP", "channel": "LIDAR_TOP", "modality": "lidar"})
    q, tr = matrix_to_quat(T_EGO_FROM_LIDAR[:3, :3]), T_EGO_FROM_LIDAR[:3, 3]
    t["calibrated_sensor"].append({"token": "cs-LIDAR_TOP", "sensor_token": "sensor-LIDAR_TOP", "translation": tr.tolist(),
                                   "rotation": q.tolist(), "camera_intrinsic": []})
    for i, cam in enumerate(CAMERAS):
        T = camera_extrinsic(i)
        t["sensor"].append({"token": f"sensor-{cam}", "channel": cam, "modality": "camera"})
        t["calibrated_sensor"].append({"token": f"cs-{cam}", "sensor_token": f"sensor-{cam}",
                                       "translation": T[:3, 3].tolist(), "rotation": matrix_to_quat(T[:3, :3]).tolist(),
                                       "camera_intrinsic": K})
    for key, cat in (("car", "vehicle.car"), ("ped", "human.pedestrian.adult"), ("animal", "animal")):
        t["instance"].append({"token": f"inst-{key}", "category_token": f"cat-{cat}", "nbr_annotations": 0,
                              "first_annotation_token": "", "last_annotation_token": ""})


def _scene(t: dict[str, list], tiny: TinyNuScenes, rng: np.random.Generator, name: str, *, n_samples: int,
           annotated: bool, t_start_us: int) -> None:
    scene_token = f"{name}-token"
    tokens = [f"{name}-sample-{k}" for k in range(n_samples)]
    tiny.sample_tokens[name] = tokens
    for k, token in enumerate(tokens):
        t["sample"].append({"token": token, "timestamp": t_start_us + k * SAMPLE_EVERY * SWEEP_US,
                            "scene_token": scene_token, "prev": tokens[k - 1] if k else "",
                            "next": tokens[k + 1] if k + 1 < n_samples else ""})
    t["scene"].append({"token": scene_token, "log_token": "log-0", "nbr_samples": n_samples, "name": name,
                       "description": f"tiny {name}", "first_sample_token": tokens[0], "last_sample_token": tokens[-1]})
    n_sweeps = (n_samples - 1) * SAMPLE_EVERY + 1
    lidar_tokens = [f"{name}-lidar-{j}" for j in range(n_sweeps)]
    tiny.lidar_times_ns[name] = []
    for j, sd_token in enumerate(lidar_tokens):
        ts = t_start_us + j * SWEEP_US
        key = j % SAMPLE_EVERY == 0
        sample = tokens[min(-(-j // SAMPLE_EVERY), n_samples - 1)]  # sweeps belong to the next sample
        rel = f"{'samples' if key else 'sweeps'}/LIDAR_TOP/{name}__LIDAR_TOP__{ts}.pcd.bin"
        points = _sweep_points(rng, ts, key and annotated)
        path = tiny.dataroot / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        points.astype(np.float32).tofile(path)
        tiny.lidar_files.append(path)
        _sample_data(t, tiny, sd_token, sample, ts, "LIDAR_TOP", rel, key, 0, 0,
                     lidar_tokens[j - 1] if j else "", lidar_tokens[j + 1] if j + 1 < n_sweeps else "")
        tiny.lidar_times_ns[name].append(ts * 1000)
    for k, token in enumerate(tokens):
        for i, cam in enumerate(CAMERAS):
            ts = t_start_us + k * SAMPLE_EVERY * SWEEP_US - 20_000 + 8_000 * i
            rel = f"samples/{cam}/{name}__{cam}__{ts}.jpg"
            path = tiny.dataroot / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            image = np.full((IMAGE_H, IMAGE_W, 3), 40 * i, np.uint8)
            path.write_bytes(cv2.imencode(".jpg", image)[1].tobytes())
            _sample_data(t, tiny, f"{name}-{cam}-{k}", token, ts, cam, rel, True, IMAGE_W, IMAGE_H, "", "")
        if annotated:
            _annotations(t, tiny, token, tokens, k)


def _sample_data(t: dict[str, list], tiny: TinyNuScenes, token: str, sample: str, ts: int, channel: str, rel: str,
                 key: bool, width: int, height: int, prev: str, nxt: str) -> None:
    T = ego_pose(ts)
    tiny.ego_poses[ts * 1000] = T
    t["ego_pose"].append({"token": f"ego-{token}", "timestamp": ts, "translation": T[:3, 3].tolist(),
                          "rotation": matrix_to_quat(T[:3, :3]).tolist()})
    t["sample_data"].append({"token": token, "sample_token": sample, "ego_pose_token": f"ego-{token}",
                             "calibrated_sensor_token": f"cs-{channel}", "timestamp": ts,
                             "fileformat": "pcd" if channel == "LIDAR_TOP" else "jpg", "is_key_frame": key,
                             "height": height, "width": width, "filename": rel, "prev": prev, "next": nxt})


def _annotations(t: dict[str, list], tiny: TinyNuScenes, token: str, tokens: list[str], k: int) -> None:
    ts = next(s["timestamp"] for s in t["sample"] if s["token"] == token)
    for key, (centre, wlh, yaw) in boxes_at(ts).items():
        if key == "animal" and k > 0:
            continue  # seen once: the devkit gives it no velocity
        last = k == len(tokens) - 1 or key == "animal"
        attrs = {"car": ["attr-vehicle.moving"], "ped": ["attr-pedestrian.standing"], "animal": []}[key]
        t["sample_annotation"].append({
            "token": f"ann-{key}-{k}", "sample_token": token, "instance_token": f"inst-{key}",
            "visibility_token": "4", "attribute_tokens": attrs, "translation": centre.tolist(), "size": wlh.tolist(),
            "rotation": yaw_to_quat(yaw).tolist(), "prev": f"ann-{key}-{k - 1}" if k else "",
            "next": "" if last else f"ann-{key}-{k + 1}", "num_lidar_pts": POINTS_PER_BOX[key], "num_radar_pts": 0})
        tiny.num_lidar_pts[{"car": "car", "ped": "pedestrian", "animal": "animal"}[key]] = POINTS_PER_BOX[key]


def _sweep_points(rng: np.random.Generator, ts_us: int, with_boxes: bool) -> np.ndarray:
    """(N, 5) x, y, z, intensity, ring in the LiDAR frame of the sweep at ts_us."""
    ego = ego_pose(ts_us)
    angle = rng.uniform(0, 2 * np.pi, 300)
    background = ego[:3, 3] + np.stack([60 * np.cos(angle), 60 * np.sin(angle), rng.uniform(-1, 2, 300)], 1)
    parts = [background]
    if with_boxes:
        for key, (centre, wlh, yaw) in boxes_at(ts_us).items():
            local = rng.uniform(-0.4, 0.4, (POINTS_PER_BOX[key], 3)) * wlh[[1, 0, 2]]
            c, s = np.cos(yaw), np.sin(yaw)
            parts.append(centre + local @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]))
    xyz_global = np.concatenate(parts)
    xyz = transform_points(invert_transform(ego @ T_EGO_FROM_LIDAR), xyz_global)
    n = len(xyz)
    return np.c_[xyz, rng.uniform(0, 100, n), np.arange(n) % 32]


def write_expansion(root: Path) -> Path:
    """maps/expansion/<LOCATION>.json with lane-1, conn-1 (left quarter turn) and lane-far."""
    x, y, yaw = LANE_START
    end = (x + LANE_LENGTH * np.cos(yaw), y + LANE_LENGTH * np.sin(yaw), yaw)
    turn = np.pi / 2 * CONNECTOR_RADIUS
    expansion = {
        "version": "1.3", "canvas_edge": [3000.0, 3000.0],
        "lane": [{"token": "lane-1"}, {"token": "lane-far"}], "lane_connector": [{"token": "conn-1"}],
        "arcline_path_3": {
            "lane-1": [{"start_pose": list(LANE_START), "end_pose": list(end), "shape": "LSL", "radius": 1000.0,
                        "segment_length": [0.0, LANE_LENGTH, 0.0]}],
            "conn-1": [{"start_pose": list(end), "end_pose": [0, 0, 0], "shape": "LSL", "radius": CONNECTOR_RADIUS,
                        "segment_length": [turn, 0.0, 0.0]}],
            "lane-far": [{"start_pose": [x + 2000.0, y, 0.0], "end_pose": [0, 0, 0], "shape": "LSL", "radius": 1000.0,
                          "segment_length": [0.0, 20.0, 0.0]}],
        },
        "connectivity": {"lane-1": {"incoming": [], "outgoing": ["conn-1"]}},
    }
    path = root / "maps" / "expansion" / f"{LOCATION}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(expansion))
    return path
