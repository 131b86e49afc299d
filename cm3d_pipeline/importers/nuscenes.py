"""Importer for a nuScenes dataroot: one log per scene, the tables read directly (no devkit needed).

- Tables: `_nuscenes_tables.NuScenesTables`. Extracts as they come are read: the optional
  attribute, visibility, log and map tables may be missing (a warning each: attributes "", no
  lanes without the log's location), the version folder is whatever the extract has.
- LiDAR: LIDAR_TOP, or the sensor table's one other `lidar` channel (another rig; `lidar=` /
  `--lidar` picks one of several).
- Keyframes are the samples (2 Hz); every sweep of that LiDAR in the scene is kept (20 Hz), each
  with the ego pose at its own timestamp, for multi-sweep accumulation. Sweep files that are
  absent (extracts often ship the keyframes only) are left out with one warning that counts
  them; a keyframe's own LiDAR file must exist. A sweep must declare fileformat "pcd"
  (5 float32 per point); its size and read-back points are checked against that. Radar is not read.
- Images: the keyframe image of each camera, with the ego pose at the image's timestamp.
- Ground truth: sample_annotation boxes (global frame), classes by the devkit's
  `category_to_detection_name` (other categories are dropped and counted), `num_lidar_pts`,
  velocity by the devkit's `box_velocity` formula (NaN where it cannot estimate it, as its
  evaluation loader keeps it), the annotation's attribute ("" when none). A split without
  annotations (v1.0-test's empty table, or an unlabelled drive with no sample_annotation.json)
  gets no /annotations topic.
- Lanes and lane connectors from the map expansion when maps/expansion/<location>.json exists
  (discretised with the devkit's arcline code, so lanes need nuscenes-devkit).
"""

from __future__ import annotations

import logging
from collections import Counter
from pathlib import Path
from typing import Sequence

import numpy as np
import pyarrow as pa

from cm3d_pipeline.boxes import barriers_from_nuscenes, boxes_table
from cm3d_pipeline.errors import DatasetError
from cm3d_pipeline.geometry import make_transform, quat_to_yaw
from cm3d_pipeline.importers._common import (
    ImageSource, ImportResult, KeyframeSource, ScenePlan, SweepSource, check_outputs, require_file, write_scene,
)
from cm3d_pipeline.importers._nuscenes_map import ExpansionMaps
from cm3d_pipeline.importers._nuscenes_tables import NuScenesTables, detection_name, find_version
from cm3d_pipeline.importers.nusc_sample import read_pcd_bin
from cm3d_pipeline.sensors.records import CameraInfo

logger = logging.getLogger(__name__)

DATASET = "nuscenes"
LIDAR = "LIDAR_TOP"  # nuScenes' one LiDAR; another rig's is read from the sensor table (lidar_channel)
LIDAR_FORMAT = "pcd"  # sample_data.fileformat of the LiDAR: .pcd.bin, x y z intensity ring as float32


def import_nuscenes(dataroot: str | Path, out_dir: str | Path, *, version: str | None = None,
                    scenes: Sequence[str] | None = None, with_map: bool = True, map_margin_m: float = 50.0,
                    overwrite: bool = False, lidar: str | None = None) -> list[ImportResult]:
    """Import scenes of a nuScenes dataroot as cm3d logs (OUT/<scene name>.mcap).

    Args:
        dataroot: folder holding <version>/ (the tables), samples/, sweeps/, maps/.
        version: table folder, e.g. "v1.0-mini", "v1.0-trainval", "v1.0-mini-extract"
            (default: the dataroot's only folder holding a scene.json).
        scenes: scene names to import (default: all scenes of the version).
        with_map: write lanes from the map expansion when present.
        map_margin_m: lanes are kept within this distance of the scene's ego trajectory box.
        overwrite: replace existing logs.
        lidar: the LiDAR channel to read (default: `lidar_channel`'s choice).

    Raises:
        DatasetError: a table or file is missing or malformed, or a scene name is unknown.
    """
    dataroot = Path(dataroot)
    tables = NuScenesTables(dataroot, version or find_version(dataroot))
    records = select_scenes(tables, scenes)
    channel = lidar_channel(tables, lidar)
    out_dir = Path(out_dir)
    check_outputs(out_dir, [r["name"] for r in records], overwrite)
    maps = ExpansionMaps(dataroot) if with_map else None
    results = []
    for i, scene in enumerate(records):
        logger.info("nuScenes scene %d/%d: %s", i + 1, len(records), scene["name"])
        plan = plan_scene(tables, scene, maps, map_margin_m=map_margin_m, lidar=channel)
        results.append(write_scene(plan, out_dir, _read_sweep, overwrite=overwrite))
    return results


def select_scenes(tables: NuScenesTables, names: Sequence[str] | None) -> list[dict]:
    """Scene records by name, in the requested order (all scenes when names is None)."""
    by_name = {s["name"]: s for s in tables.rows("scene")}
    if names is None:
        return sorted(by_name.values(), key=lambda s: s["name"])
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise DatasetError(tables.table_root / "scene.json", f"no scenes named {unknown}")
    return [by_name[n] for n in dict.fromkeys(names)]


def lidar_channel(tables: NuScenesTables, wanted: str | None = None) -> str:
    """The LiDAR channel to read: `wanted`, else LIDAR_TOP, else the sensor table's only lidar.

    Raises:
        DatasetError: `wanted` is not a lidar of the sensor table, or there is no lidar, or several
            and none of them is LIDAR_TOP (naming them, and --lidar).
    """
    lidars = sorted(r["channel"] for r in tables.rows("sensor") if r.get("modality") == "lidar")
    where = tables.table_root / "sensor.json"
    if wanted is not None:
        if wanted not in lidars:
            raise DatasetError(where, f"no lidar channel {wanted!r} (lidar channels: {lidars or 'none'})")
        return wanted
    if LIDAR in lidars:
        return LIDAR
    if len(lidars) == 1:
        logger.info("%s: LiDAR channel %s (the sensor table's only lidar)", where, lidars[0])
        return lidars[0]
    what = "no sensor has modality 'lidar'" if not lidars else f"several lidar channels {lidars}: pick one with --lidar"
    raise DatasetError(where, f"cannot tell which LiDAR to read ({what})")


# -- planning -------------------------------------------------------------------------------------
def plan_scene(tables: NuScenesTables, scene: dict, maps: ExpansionMaps | None, *, map_margin_m: float = 50.0,
               lidar: str = LIDAR) -> ScenePlan:
    """The plan of one scene (see module docstring) from channel `lidar`; checks every keyframe file exists."""
    listed_in = tables.table_root / "sample_data.json"
    samples = _samples(tables, scene)
    first = samples[0]
    if lidar not in first["data"]:
        raise DatasetError(listed_in, f"scene {scene['name']}: first sample has no {lidar} data")
    lidar_cs = tables.get("calibrated_sensor", tables.get("sample_data", first["data"][lidar])["calibrated_sensor_token"])
    cameras = _cameras(tables, first)
    plan = ScenePlan(name=scene["name"], dataset=DATASET, cameras=list(cameras.values()),
                     T_ego_from_lidar=make_transform(lidar_cs["rotation"], lidar_cs["translation"]),
                     sweeps=_sweeps(tables, scene, first, lidar), images=[], keyframes=[],
                     description=f"{scene.get('description', '')} (nuScenes {tables.version} at {tables.dataroot})")
    annotated = len(tables.rows("sample_annotation")) > 0
    for frame, sample in enumerate(samples):
        if lidar not in sample["data"]:
            raise DatasetError(listed_in, f"scene {scene['name']}: sample {sample['token']} has no {lidar} keyframe data")
        lidar_sd = tables.get("sample_data", sample["data"][lidar])
        camera_times: dict[str, int | None] = {cam: None for cam in cameras}
        for cam in cameras:
            if cam not in sample["data"]:
                continue
            sd = tables.get("sample_data", sample["data"][cam])
            path = require_file(tables.dataroot / sd["filename"], listed_in)
            plan.images.append(ImageSource(cam, sd["timestamp"] * 1000, path, _ego_pose(tables, sd)))
            camera_times[cam] = sd["timestamp"] * 1000
        t_lidar = lidar_sd["timestamp"] * 1000
        boxes = _boxes(tables, sample, scene["name"], frame, t_lidar, plan.dropped) if annotated else None
        plan.keyframes.append(KeyframeSource(sample["token"], t_lidar, camera_times, boxes))
    if maps is not None:
        location = tables.location(scene)
        if location is not None:
            xy = np.array([s.T_global_from_ego[:2, 3] for s in plan.sweeps])
            plan.lanes = maps.lanes_near(location, xy.min(0), xy.max(0), map_margin_m)
    return plan


def _samples(tables: NuScenesTables, scene: dict) -> list[dict]:
    samples, token = [], scene["first_sample_token"]
    while token:
        sample = tables.get("sample", token, referenced_by=f"scene {scene['name']}")
        samples.append(sample)
        token = sample["next"]
    return samples


def _ego_pose(tables: NuScenesTables, sd: dict) -> np.ndarray:
    pose = tables.get("ego_pose", sd["ego_pose_token"], referenced_by=f"sample_data {sd['token']}")
    return make_transform(pose["rotation"], pose["translation"])


def _cameras(tables: NuScenesTables, sample: dict) -> dict[str, CameraInfo]:
    """Calibration of every camera with data in the scene's first sample (static per scene)."""
    cameras = {}
    for channel, token in sample["data"].items():
        sd = tables.get("sample_data", token)
        if sd["sensor_modality"] != "camera":
            continue  # radar (and anything else) is not read
        cs = tables.get("calibrated_sensor", sd["calibrated_sensor_token"])
        cameras[channel] = CameraInfo(name=channel, width=int(sd["width"]), height=int(sd["height"]),
                                      K=np.asarray(cs["camera_intrinsic"], dtype=np.float64),
                                      T_ego_from_camera=make_transform(cs["rotation"], cs["translation"]))
    return dict(sorted(cameras.items()))


def _read_sweep(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    return read_pcd_bin(path, 5, declared=f"sample_data declares fileformat {LIDAR_FORMAT!r}: 5 float32 per point")


def _sweeps(tables: NuScenesTables, scene: dict, first_sample: dict, lidar: str) -> list[SweepSource]:
    """Every sample_data of channel `lidar` in the scene (keyframes and sweeps) whose file exists, in time order.

    A keyframe's file must exist; absent sweep files are left out with one warning for the scene.
    """
    listed_in = tables.table_root / "sample_data.json"
    sd = tables.get("sample_data", first_sample["data"][lidar])
    while sd["prev"]:
        sd = tables.get("sample_data", sd["prev"])
    sweeps, calib, absent = [], sd["calibrated_sensor_token"], 0
    while True:
        if tables.get("sample", sd["sample_token"])["scene_token"] == scene["token"]:
            if sd.get("fileformat") != LIDAR_FORMAT:
                raise DatasetError(listed_in, f"{lidar} sample_data {sd['token']} declares fileformat "
                                   f"{sd.get('fileformat')!r}; only {LIDAR_FORMAT!r} (.pcd.bin, 5 float32 per point) is read")
            if sd["calibrated_sensor_token"] != calib:
                logger.warning("scene %s: %s calibration changes at %d us; the first is used",
                               scene["name"], lidar, sd["timestamp"])
                calib = sd["calibrated_sensor_token"]
            path = tables.dataroot / sd["filename"]
            if sd["is_key_frame"] or path.is_file():
                sweeps.append(SweepSource(sd["timestamp"] * 1000, require_file(path, listed_in), _ego_pose(tables, sd)))
            else:
                absent += 1
        if not sd["next"]:
            break
        sd = tables.get("sample_data", sd["next"])
    if absent:
        logger.warning("scene %s: %d of %d %s sweep files listed in %s are absent; the log holds the other %d "
                       "(keyframes included)", scene["name"], absent, absent + len(sweeps), lidar, listed_in, len(sweeps))
    return sweeps


def _boxes(tables: NuScenesTables, sample: dict, scene: str, frame: int, t_lidar: int, dropped: Counter) -> pa.Table:
    """The sample's annotations as BOX_SCHEMA rows (global frame)."""
    cols: dict[str, list] = {k: [] for k in ("class", "x", "y", "z", "length", "width", "height", "yaw", "vx", "vy",
                                             "track_id", "num_points", "attribute")}
    for token in sample["anns"]:
        ann = tables.get("sample_annotation", token)
        cls = detection_name(ann["category_name"])
        if cls is None:
            dropped[ann["category_name"]] += 1
            continue
        w, l, h = ann["size"]  # nuScenes size is [w, l, h]
        velocity = tables.box_velocity(token)[:2]
        values = {"class": cls, "x": ann["translation"][0], "y": ann["translation"][1], "z": ann["translation"][2],
                  "length": l, "width": w, "height": h, "yaw": quat_to_yaw(ann["rotation"]),
                  "vx": float(velocity[0]), "vy": float(velocity[1]), "track_id": ann["instance_token"],
                  "num_points": int(ann["num_lidar_pts"]), "attribute": tables.attribute_name(ann)}
        for key, value in values.items():
            cols[key].append(value)
    geometric = {k: np.asarray(cols[k], dtype=np.float64) for k in ("x", "y", "z", "length", "width", "height", "yaw")}
    geometric["length"], geometric["width"], geometric["yaw"] = barriers_from_nuscenes(
        cols["class"], geometric["length"], geometric["width"], geometric["yaw"])
    return boxes_table({**cols, **geometric, "scene": scene, "frame": frame, "timestamp": t_lidar, "score": 1.0,
                        "source": "ground_truth", "heading_source": "ground_truth"})
