"""Importer for a nuScenes dataroot, read with the official nuscenes-devkit: one log per scene.

- Keyframes are the samples (2 Hz); every LIDAR_TOP sweep of the scene is kept (20 Hz), each
  with the ego pose at its own timestamp, for multi-sweep accumulation. A sweep must declare
  fileformat "pcd" (5 float32 per point); its size and read-back points are checked against that.
- Images: the keyframe image of each camera, with the ego pose at the image's timestamp.
- Ground truth: sample_annotation boxes (global frame), classes by the devkit's
  `category_to_detection_name` (other categories are dropped and counted), `num_lidar_pts`,
  velocity from `nusc.box_velocity` (NaN where the devkit cannot estimate it, as its
  evaluation loader keeps it), the annotation's attribute ("" when none). A split without
  annotations (v1.0-test) gets no /annotations topic.
- Lanes and lane connectors from the map expansion when maps/expansion/<location>.json exists.
"""

from __future__ import annotations

import json
import logging
from collections import Counter
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pyarrow as pa

from cm3d_pipeline.boxes import barriers_from_nuscenes, boxes_table
from cm3d_pipeline.errors import DatasetError, MissingExtraError
from cm3d_pipeline.geometry import make_transform, quat_to_yaw
from cm3d_pipeline.importers._common import (
    ImageSource, ImportResult, KeyframeSource, ScenePlan, SweepSource, check_outputs, require_file, write_scene,
)
from cm3d_pipeline.importers._nuscenes_map import ExpansionMaps
from cm3d_pipeline.importers.nusc_sample import read_pcd_bin
from cm3d_pipeline.sensors.records import CameraInfo

logger = logging.getLogger(__name__)

DATASET = "nuscenes"
LIDAR = "LIDAR_TOP"
LIDAR_FORMAT = "pcd"  # sample_data.fileformat of LIDAR_TOP: .pcd.bin, x y z intensity ring as float32
TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
          "log", "scene", "sample", "sample_data", "sample_annotation", "map")


def import_nuscenes(dataroot: str | Path, out_dir: str | Path, *, version: str = "v1.0-mini",
                    scenes: Sequence[str] | None = None, with_map: bool = True, map_margin_m: float = 50.0,
                    overwrite: bool = False) -> list[ImportResult]:
    """Import scenes of a nuScenes dataroot as cm3d logs (OUT/<scene name>.mcap).

    Args:
        dataroot: folder holding <version>/ (the tables), samples/, sweeps/, maps/.
        version: table folder, e.g. "v1.0-mini", "v1.0-trainval".
        scenes: scene names to import (default: all scenes of the version).
        with_map: write lanes from the map expansion when present.
        map_margin_m: lanes are kept within this distance of the scene's ego trajectory box.
        overwrite: replace existing logs.

    Raises:
        MissingExtraError: nuscenes-devkit is not installed.
        DatasetError: a table or file is missing or malformed, or a scene name is unknown.
    """
    dataroot = Path(dataroot)
    nusc = load_devkit(dataroot, version)
    records = select_scenes(nusc, scenes, dataroot / version / "scene.json")
    out_dir = Path(out_dir)
    check_outputs(out_dir, [r["name"] for r in records], overwrite)
    maps = ExpansionMaps(dataroot) if with_map else None
    results = []
    for i, scene in enumerate(records):
        logger.info("nuScenes scene %d/%d: %s", i + 1, len(records), scene["name"])
        plan = plan_scene(nusc, scene, maps, map_margin_m=map_margin_m)
        results.append(write_scene(plan, out_dir, _read_sweep, overwrite=overwrite))
    return results


def load_devkit(dataroot: Path, version: str) -> Any:
    """A NuScenes instance, after checking the tables and map masks it needs exist.

    Raises:
        MissingExtraError, DatasetError: see `import_nuscenes`.
    """
    try:
        from nuscenes.nuscenes import NuScenes
    except ImportError as exc:
        raise MissingExtraError("nuscenes", "nuscenes", "cm3d import nuscenes") from exc
    table_root = dataroot / version
    if not table_root.is_dir():
        raise DatasetError(table_root, "no such nuScenes table folder (check DATAROOT and --version)")
    for table in TABLES:
        path = table_root / f"{table}.json"
        if not path.is_file():
            raise DatasetError(path, "required nuScenes table is missing")
    map_table = table_root / "map.json"
    try:
        map_records = json.loads(map_table.read_text(encoding="utf-8"))
        for record in map_records:
            require_file(dataroot / record["filename"], map_table)
    except (ValueError, KeyError, TypeError) as exc:
        raise DatasetError(map_table, f"malformed map table ({type(exc).__name__}: {exc})") from exc
    try:
        return NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    except (AssertionError, KeyError, ValueError, IndexError, TypeError) as exc:
        raise DatasetError(table_root, f"the nuScenes devkit cannot load the tables ({type(exc).__name__}: {exc})") from exc


def select_scenes(nusc: Any, names: Sequence[str] | None, scene_table: Path) -> list[dict]:
    """Scene records by name, in the requested order (all scenes when names is None)."""
    by_name = {s["name"]: s for s in nusc.scene}
    if names is None:
        return sorted(by_name.values(), key=lambda s: s["name"])
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise DatasetError(scene_table, f"no scenes named {unknown}")
    return [by_name[n] for n in dict.fromkeys(names)]


# -- planning -------------------------------------------------------------------------------------
def plan_scene(nusc: Any, scene: dict, maps: ExpansionMaps | None, *, map_margin_m: float = 50.0) -> ScenePlan:
    """The plan of one scene (see module docstring); checks every sweep and image file exists."""
    table_root = Path(nusc.dataroot) / nusc.version
    samples = _samples(nusc, scene)
    first = samples[0]
    if LIDAR not in first["data"]:
        raise DatasetError(table_root / "sample_data.json", f"scene {scene['name']}: first sample has no {LIDAR} data")
    lidar_cs = nusc.get("calibrated_sensor", nusc.get("sample_data", first["data"][LIDAR])["calibrated_sensor_token"])
    cameras = _cameras(nusc, first)
    plan = ScenePlan(name=scene["name"], dataset=DATASET, cameras=list(cameras.values()),
                     T_ego_from_lidar=make_transform(lidar_cs["rotation"], lidar_cs["translation"]),
                     sweeps=_sweeps(nusc, scene, first, table_root), images=[], keyframes=[],
                     description=f"{scene.get('description', '')} (nuScenes {nusc.version} at {nusc.dataroot})")
    annotated = len(nusc.sample_annotation) > 0
    for frame, sample in enumerate(samples):
        lidar_sd = nusc.get("sample_data", sample["data"][LIDAR])
        camera_times: dict[str, int | None] = {cam: None for cam in cameras}
        for cam in cameras:
            if cam not in sample["data"]:
                continue
            sd = nusc.get("sample_data", sample["data"][cam])
            path = require_file(Path(nusc.dataroot) / sd["filename"], table_root / "sample_data.json")
            plan.images.append(ImageSource(cam, sd["timestamp"] * 1000, path, _ego_pose(nusc, sd)))
            camera_times[cam] = sd["timestamp"] * 1000
        t_lidar = lidar_sd["timestamp"] * 1000
        boxes = _boxes(nusc, sample, scene["name"], frame, t_lidar, plan.dropped) if annotated else None
        plan.keyframes.append(KeyframeSource(sample["token"], t_lidar, camera_times, boxes))
    if maps is not None:
        xy = np.array([s.T_global_from_ego[:2, 3] for s in plan.sweeps])
        location = nusc.get("log", scene["log_token"])["location"]
        plan.lanes = maps.lanes_near(location, xy.min(0), xy.max(0), map_margin_m)
    return plan


def _samples(nusc: Any, scene: dict) -> list[dict]:
    samples, token = [], scene["first_sample_token"]
    while token:
        sample = nusc.get("sample", token)
        samples.append(sample)
        token = sample["next"]
    return samples


def _ego_pose(nusc: Any, sd: dict) -> np.ndarray:
    pose = nusc.get("ego_pose", sd["ego_pose_token"])
    return make_transform(pose["rotation"], pose["translation"])


def _cameras(nusc: Any, sample: dict) -> dict[str, CameraInfo]:
    """Calibration of every camera with data in the scene's first sample (static per scene)."""
    cameras = {}
    for channel, token in sample["data"].items():
        sd = nusc.get("sample_data", token)
        if sd["sensor_modality"] != "camera":
            continue
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        cameras[channel] = CameraInfo(name=channel, width=int(sd["width"]), height=int(sd["height"]),
                                      K=np.asarray(cs["camera_intrinsic"], dtype=np.float64),
                                      T_ego_from_camera=make_transform(cs["rotation"], cs["translation"]))
    return dict(sorted(cameras.items()))


def _read_sweep(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    return read_pcd_bin(path, 5, declared=f"sample_data declares fileformat {LIDAR_FORMAT!r}: 5 float32 per point")


def _sweeps(nusc: Any, scene: dict, first_sample: dict, table_root: Path) -> list[SweepSource]:
    """Every LIDAR_TOP sample_data of the scene (keyframes and sweeps), in time order."""
    sd = nusc.get("sample_data", first_sample["data"][LIDAR])
    while sd["prev"]:
        sd = nusc.get("sample_data", sd["prev"])
    sweeps, calib = [], sd["calibrated_sensor_token"]
    while True:
        if nusc.get("sample", sd["sample_token"])["scene_token"] == scene["token"]:
            if sd.get("fileformat") != LIDAR_FORMAT:
                raise DatasetError(table_root / "sample_data.json", f"{LIDAR} sample_data {sd['token']} declares fileformat "
                                   f"{sd.get('fileformat')!r}; only {LIDAR_FORMAT!r} (.pcd.bin, 5 float32 per point) is read")
            if sd["calibrated_sensor_token"] != calib:
                logger.warning("scene %s: %s calibration changes at %d us; the first is used",
                               scene["name"], LIDAR, sd["timestamp"])
                calib = sd["calibrated_sensor_token"]
            path = require_file(Path(nusc.dataroot) / sd["filename"], table_root / "sample_data.json")
            sweeps.append(SweepSource(sd["timestamp"] * 1000, path, _ego_pose(nusc, sd)))
        if not sd["next"]:
            break
        sd = nusc.get("sample_data", sd["next"])
    return sweeps


def _boxes(nusc: Any, sample: dict, scene: str, frame: int, t_lidar: int, dropped: Counter) -> pa.Table:
    """The sample's annotations as BOX_SCHEMA rows (global frame)."""
    from nuscenes.eval.detection.utils import category_to_detection_name

    cols: dict[str, list] = {k: [] for k in ("class", "x", "y", "z", "length", "width", "height", "yaw", "vx", "vy",
                                             "track_id", "num_points", "attribute")}
    for token in sample["anns"]:
        ann = nusc.get("sample_annotation", token)
        cls = category_to_detection_name(ann["category_name"])
        if cls is None:
            dropped[ann["category_name"]] += 1
            continue
        w, l, h = ann["size"]  # nuScenes size is [w, l, h]
        velocity = nusc.box_velocity(token)[:2]
        attrs = ann["attribute_tokens"]
        values = {"class": cls, "x": ann["translation"][0], "y": ann["translation"][1], "z": ann["translation"][2],
                  "length": l, "width": w, "height": h, "yaw": quat_to_yaw(ann["rotation"]),
                  "vx": float(velocity[0]), "vy": float(velocity[1]), "track_id": ann["instance_token"],
                  "num_points": int(ann["num_lidar_pts"]),
                  "attribute": nusc.get("attribute", attrs[0])["name"] if attrs else ""}
        for key, value in values.items():
            cols[key].append(value)
    geometric = {k: np.asarray(cols[k], dtype=np.float64) for k in ("x", "y", "z", "length", "width", "height", "yaw")}
    geometric["length"], geometric["width"], geometric["yaw"] = barriers_from_nuscenes(
        cols["class"], geometric["length"], geometric["width"], geometric["yaw"])
    return boxes_table({**cols, **geometric, "scene": scene, "frame": frame, "timestamp": t_lidar, "score": 1.0,
                        "source": "ground_truth", "heading_source": "ground_truth"})
