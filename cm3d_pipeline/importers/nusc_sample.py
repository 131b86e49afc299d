"""Importer for the small nuScenes sample format: an mmdet3d (v1.1) info pickle plus its files.

Layout (as mmdetection3d's demo/data/nuscenes): one `.pkl` with `metainfo` and `data_list`; each
sample has `token`, `timestamp` (s), `ego2global`, `lidar_points` {lidar_path, lidar2ego},
optional `lidar_sweeps`, `images` {CAM: img_path, cam2img, cam2ego, lidar2cam, timestamp} and
`instances` with `bbox_3d` = [x, y, z_centre, l, w, h, yaw] in the LiDAR frame, `velocity`
(LiDAR frame), `num_lidar_pts`; `cam_instances` carry the attribute labels. Files are looked up
relative to the pickle's folder (as listed, under samples/<channel>/ or sweeps/<channel>/, or
by file name).

The pickle holds the ego pose only at the LiDAR time. Each camera's ego pose at its own time is
derived from lidar2cam (which mmdet3d built from the ego poses at both times):
T_global_from_ego(cam) = T_global_from_ego(lidar) @ T_ego_from_lidar @ inv(lidar2cam) @ inv(cam2ego),
so that projecting a LiDAR point through the log reproduces the pickle's lidar2cam.

nuScenes boxes are upright in the global frame; mmdet3d rotated them into the LiDAR frame and
kept only the heading there (and dropped the z of the velocity). Both are inverted exactly with
`lift_horizontal`.
"""

from __future__ import annotations

import logging
import pickle
from collections import Counter
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.boxes import barriers_from_nuscenes, boxes_table
from cm3d_pipeline.classes import CLASS_INDEX
from cm3d_pipeline.errors import DatasetError
from cm3d_pipeline.geometry import transform_points
from cm3d_pipeline.importers._common import (
    ImageSource, ImportResult, KeyframeSource, ScenePlan, SweepSource, as_rigid, attributes_from_motion,
    check_outputs, check_plausible_points, lift_horizontal, load_data_json, require_file, safe_scene_name, seconds_to_ns, write_scene,
)
from cm3d_pipeline.sensors.records import CameraInfo

logger = logging.getLogger(__name__)

DATASET = "nuscenes-sample"
_CAM_MATCH_M = 0.2  # a cam_instances box matches an instance when their centres are this close


def import_nusc_sample(src: str | Path, out_dir: str | Path, *, scene_name: str | None = None,
                       overwrite: bool = False) -> list[ImportResult]:
    """Import an mmdet3d nuScenes info pickle and its files as cm3d logs.

    Args:
        src: the .pkl file, or a folder holding exactly one.
        out_dir: where OUT/<scene>.mcap is written.
        scene_name: name of the scene when the pickle holds one scene; default: the samples'
            `scene_name` or `scene_token` when present, else the pickle's file stem (the nuScenes
            log name for mmdet3d's demo file), with characters other than letters, digits, '_',
            '-' and '.' replaced by '_'.
        overwrite: replace existing logs.

    Returns:
        One result per scene written.

    Raises:
        DatasetError: the pickle or a file it lists is missing or malformed.
    """
    pkl_path = _find_pickle(Path(src))
    info = _load_pickle(pkl_path)
    groups = _group_by_scene(info["data_list"], pkl_path, scene_name)
    out_dir = Path(out_dir)
    check_outputs(out_dir, groups, overwrite)
    label_names = {int(i): name for name, i in info.get("metainfo", {}).get("categories", {}).items() if int(i) >= 0}
    results = []
    for name, samples in groups.items():
        plan = plan_scene(name, samples, pkl_path, label_names)
        declared = {sweep.path: sweep.num_features for sweep in plan.sweeps}
        results.append(write_scene(plan, out_dir, lambda path: read_pcd_bin(path, declared[path]), overwrite=overwrite))
    return results



def read_pcd_bin(path: Path, num_features: int = 5, *, declared: str = "") -> tuple[NDArray, NDArray | None]:
    """A LIDAR_TOP .pcd.bin of `num_features` float32 per point (x, y, z, intensity[, ring, ...], as the
    pickle's `num_pts_feats` declares; nuScenes: 5) -> points (N, 4), ring (N,) or None when 4 features.
    `declared` says in errors who declared the layout (default: the pickle's num_pts_feats).

    Raises:
        DatasetError: unreadable; the size is not a whole number of such points; or the points read
            back are implausible (non-finite, farther than MAX_POINT_RANGE_M, negative intensity),
            which is what reading a file with another layout than the declared one gives.
    """
    try:
        data = np.fromfile(path, dtype=np.uint8)  # bytes: fromfile as float32 would drop a partial last value
    except OSError as exc:
        raise DatasetError(path, f"cannot read ({exc.strerror})") from exc
    declared = declared or f"the pickle declares num_pts_feats {num_features}"
    if data.size % (4 * num_features):
        raise DatasetError(path, f"{data.size} bytes is not a whole number of {num_features}-float32 points ({declared})")
    raw = data.view(np.float32).reshape(-1, num_features)
    points = np.ascontiguousarray(raw[:, :4])
    check_plausible_points(points, path, f"is the file really {num_features} float32 per point ({declared})?")
    ring = np.ascontiguousarray(raw[:, 4]) if num_features >= 5 else None
    return points, ring


def _num_features(block: dict, default: int | None, where: Path) -> int:
    """`num_pts_feats` of a `lidar_points` block: an int >= 4 (x, y, z, intensity first); `default` when absent."""
    value = block.get("num_pts_feats", default)
    if value is None:
        return 5  # the nuScenes layout, as mmdet3d writes it
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 4:
        raise DatasetError(where, f"lidar_points.num_pts_feats is {value!r}; expected an integer >= 4 (x, y, z, intensity, ...)")
    return int(value)


# -- reading the pickle ---------------------------------------------------------------------------
def _find_pickle(src: Path) -> Path:
    if src.is_file():
        return src
    if not src.is_dir():
        raise DatasetError(src, "no such file or folder (expected an mmdet3d info .pkl or its folder)")
    found = sorted(src.glob("*.pkl"))
    if len(found) != 1:
        raise DatasetError(src, f"expected exactly one info .pkl in the folder, found {len(found)}")
    return found[0]


def _load_pickle(path: Path) -> dict:
    try:
        with open(path, "rb") as f:
            info = pickle.load(f)
    except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ModuleNotFoundError) as exc:
        raise DatasetError(path, f"cannot load the info pickle ({type(exc).__name__}: {exc})") from exc
    if not isinstance(info, dict) or not isinstance(info.get("data_list"), list) or not info["data_list"]:
        raise DatasetError(path, "not an mmdet3d v1.1 info file (no non-empty 'data_list')")
    return info


def _group_by_scene(data_list: list[dict], pkl_path: Path, scene_name: str | None) -> dict[str, list[dict]]:
    groups: dict[str, list[dict]] = {}
    for sample in data_list:
        key = safe_scene_name(str(sample.get("scene_name") or sample.get("scene_token") or pkl_path.stem))
        groups.setdefault(key, []).append(sample)
    if scene_name is not None:
        if len(groups) > 1:
            raise DatasetError(pkl_path, f"--scene-name given but the pickle holds {len(groups)} scenes")
        groups = {scene_name: next(iter(groups.values()))}
    for samples in groups.values():
        samples.sort(key=lambda s: float(s["timestamp"]))
    return groups


def _field(sample: dict, *keys: str, where: Path) -> Any:
    value: Any = sample
    for key in keys:
        if not isinstance(value, dict) or key not in value:
            raise DatasetError(where, f"sample {sample.get('token', '?')}: missing field {'.'.join(keys)}")
        value = value[key]
    return value


def _resolve(root: Path, listed: str, channel: str, pkl_path: Path) -> Path:
    """Find a file the pickle lists: as given, under samples|sweeps/<channel>/, or by name."""
    rel = Path(listed)
    candidates = [rel] if rel.is_absolute() else [root / rel]
    candidates += [root / "samples" / channel / rel.name, root / "sweeps" / channel / rel.name, root / rel.name]
    for path in candidates:
        if path.is_file():
            return path
    return require_file(candidates[0], pkl_path)


# -- planning -------------------------------------------------------------------------------------
def plan_scene(name: str, samples: list[dict], pkl_path: Path, label_names: dict[int, str]) -> ScenePlan:
    """Build the plan of one scene from its samples (sorted by time); checks every file exists."""
    root = pkl_path.parent
    first = samples[0]
    T_ego_from_lidar = as_rigid(_field(first, "lidar_points", "lidar2ego", where=pkl_path))
    cameras = _cameras(first, root, pkl_path)
    plan = ScenePlan(name=name, dataset=DATASET, cameras=list(cameras.values()), T_ego_from_lidar=T_ego_from_lidar,
                     sweeps=[], images=[], keyframes=[], description=f"nusc-sample import of {pkl_path} (mmdet3d info)")
    sweep_times: set[int] = set()
    for frame, sample in enumerate(samples):
        t_lidar = seconds_to_ns(_field(sample, "timestamp", where=pkl_path))
        T_global_from_ego = as_rigid(_field(sample, "ego2global", where=pkl_path))
        lidar_path = _resolve(root, _field(sample, "lidar_points", "lidar_path", where=pkl_path), "LIDAR_TOP", pkl_path)
        dims = _num_features(sample["lidar_points"], None, pkl_path)
        _add_sweep(plan, sweep_times, SweepSource(t_lidar, lidar_path, T_global_from_ego, dims))
        for sweep in sample.get("lidar_sweeps", []) or []:
            path = _resolve(root, _field(sweep, "lidar_points", "lidar_path", where=pkl_path), "LIDAR_TOP", pkl_path)
            T_sweep = as_rigid(_field(sweep, "ego2global", where=pkl_path))
            _add_sweep(plan, sweep_times, SweepSource(seconds_to_ns(_field(sweep, "timestamp", where=pkl_path)), path, T_sweep,
                                                      _num_features(sweep["lidar_points"], dims, pkl_path)))
        T_global_from_lidar = T_global_from_ego @ T_ego_from_lidar
        camera_times: dict[str, int | None] = {cam: None for cam in cameras}
        for cam, image in sample.get("images", {}).items():
            if cam not in cameras or not image.get("img_path"):
                continue  # a camera without calibration in the first sample is not declared
            t_cam = seconds_to_ns(_field(image, "timestamp", where=pkl_path))
            lidar2cam = as_rigid(_field(image, "lidar2cam", where=pkl_path))
            T_cam = T_global_from_lidar @ np.linalg.inv(lidar2cam) @ np.linalg.inv(cameras[cam].T_ego_from_camera)
            path = _resolve(root, image["img_path"], cam, pkl_path)
            plan.images.append(ImageSource(cam, t_cam, path, T_cam))
            camera_times[cam] = t_cam
        boxes = _boxes(sample, T_global_from_lidar, label_names, name, frame, t_lidar, plan.dropped, pkl_path)
        plan.keyframes.append(KeyframeSource(str(sample.get("token", frame)), t_lidar, camera_times, boxes))
    plan.sweeps.sort(key=lambda s: s.timestamp_ns)
    return plan


def _add_sweep(plan: ScenePlan, seen: set[int], sweep: SweepSource) -> None:
    if sweep.timestamp_ns not in seen:
        seen.add(sweep.timestamp_ns)
        plan.sweeps.append(sweep)


def _cameras(sample: dict, root: Path, pkl_path: Path) -> dict[str, CameraInfo]:
    """Static calibration of every camera with an image in the first sample."""
    cameras = {}
    for cam, image in sample.get("images", {}).items():
        if not image.get("img_path"):
            continue
        K = np.asarray(_field(image, "cam2img", where=pkl_path), dtype=np.float64)[:3, :3]
        width, height = image.get("width"), image.get("height")
        if not width or not height:
            width, height = _image_size(_resolve(root, image["img_path"], cam, pkl_path))
        cameras[cam] = CameraInfo(name=cam, width=int(width), height=int(height), K=K,
                                  T_ego_from_camera=as_rigid(_field(image, "cam2ego", where=pkl_path)))
    return cameras


def _image_size(path: Path) -> tuple[int, int]:
    decoded = cv2.imdecode(np.fromfile(path, dtype=np.uint8), cv2.IMREAD_GRAYSCALE)
    if decoded is None:
        raise DatasetError(path, "cannot decode the image")
    return int(decoded.shape[1]), int(decoded.shape[0])


def _boxes(sample: dict, T_global_from_lidar: NDArray, label_names: dict[int, str], scene: str, frame: int,
           t_lidar: int, dropped: Counter, pkl_path: Path):
    """The sample's instances as BOX_SCHEMA rows in the global frame; unmapped labels are counted."""
    instances = sample.get("instances", [])
    keep, classes = [], []
    for i, inst in enumerate(instances):
        label = int(_field(inst, "bbox_label_3d", where=pkl_path))
        cls = label_names.get(label)
        if cls is None or cls not in CLASS_INDEX:
            dropped[f"label {label}" if cls is None else cls] += 1
            continue
        keep.append(i)
        classes.append(cls)
    box = np.asarray([instances[i]["bbox_3d"] for i in keep], dtype=np.float64).reshape(-1, 7)
    vel = np.asarray([instances[i].get("velocity", [np.nan, np.nan])[:2] for i in keep], dtype=np.float64).reshape(-1, 2)
    R = T_global_from_lidar[:3, :3]
    centre = transform_points(T_global_from_lidar, box[:, :3])
    # Barriers turn to cm3d's way round in the frame the pickle gives them (LiDAR), then are lifted.
    length, width, yaw_lidar = barriers_from_nuscenes(classes, box[:, 3], box[:, 4], box[:, 6])
    heading = lift_horizontal(R, np.stack([np.cos(yaw_lidar), np.sin(yaw_lidar)], 1))
    v_global = lift_horizontal(R, vel)
    own = [instances[i].get("attr_label") for i in keep]
    attributes = _attributes(sample, box, classes, v_global, own)
    yaw = np.arctan2(heading[:, 1], heading[:, 0])
    return boxes_table({
        "scene": scene, "frame": frame, "timestamp": t_lidar, "class": classes, "score": 1.0,
        "x": centre[:, 0], "y": centre[:, 1], "z": centre[:, 2],
        "length": length, "width": width, "height": box[:, 5], "yaw": yaw, "vx": v_global[:, 0], "vy": v_global[:, 1],
        "source": "ground_truth", "heading_source": "ground_truth",
        "track_id": [str(instances[i].get("instance_token", f"{frame}:{i}")) for i in keep],
        "num_points": [int(instances[i].get("num_lidar_pts", -1)) for i in keep], "attribute": attributes,
    })


def _attributes(sample: dict, box_lidar: NDArray, classes: list[str], v_global: NDArray,
                own_labels: list[Any]) -> list[str]:
    """Attribute per box: the instance's attr_label, else that of the cam_instances box with the
    same centre (mmdet3d's v1.1 files keep attributes only there), else the class default for
    its speed (data/importer_attributes.json)."""
    names = load_data_json("importer_attributes.json")["mmdet3d_attribute_names"]
    fallback = attributes_from_motion(classes, np.linalg.norm(v_global, axis=1))
    from_cameras = _cam_attribute_labels(sample, box_lidar)
    out = []
    for i, (own, cam) in enumerate(zip(own_labels, from_cameras)):
        label = int(own) if own is not None else cam
        if label is None or not 0 <= label < len(names):
            out.append(fallback[i])
        else:
            out.append("" if names[label] == "None" else names[label])
    return out


def _cam_attribute_labels(sample: dict, box_lidar: NDArray) -> list[int | None]:
    labels: list[int | None] = [None] * len(box_lidar)
    for cam, cam_boxes in (sample.get("cam_instances") or {}).items():
        lidar2cam = sample.get("images", {}).get(cam, {}).get("lidar2cam")
        if lidar2cam is None or not cam_boxes or not len(box_lidar):
            continue
        centres_cam = transform_points(np.asarray(lidar2cam, dtype=np.float64), box_lidar[:, :3])
        for cam_box in cam_boxes:
            if "attr_label" not in cam_box or "bbox_3d" not in cam_box:
                continue
            d = np.linalg.norm(centres_cam - np.asarray(cam_box["bbox_3d"][:3], dtype=np.float64), axis=1)
            j = int(np.argmin(d))
            if d[j] < _CAM_MATCH_M and labels[j] is None:
                labels[j] = int(cam_box["attr_label"])
    return labels
