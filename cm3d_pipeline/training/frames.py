"""Training frames: which keyframes, their points, and their target boxes in the LiDAR frame.

A frame is a (scene, keyframe index) pair. Points come from the sensor log (the keyframe's
sweep plus past sweeps, moved into the keyframe's LiDAR frame by `accumulate_sweeps`) or from
the stored `lidar_sweeps` asset. Targets come from any box asset in the label store
(`fused_pseudo_labels`, `ground_truth_boxes`, self-training labels), are validated once, and
are converted once from the global frame to the keyframe LiDAR frame, the trainer's frame:
(M, 9) float32 [x, y, z, length, width, height, yaw, vx, vy] and (M,) class indices.
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from cm3d_pipeline.evaluation.results_json import SampleRecord
from cm3d_pipeline.failures import FrameFailure
from cm3d_pipeline.geometry import invert_transform, make_transform
from cm3d_pipeline.labeling.accumulate import accumulate_sweeps
from cm3d_pipeline.labelstore import LabelStore
from cm3d_pipeline.scenes import frame_key
from cm3d_pipeline.sensors.reader import SceneLog
from cm3d_pipeline.storage import as_path, list_dir
from cm3d_pipeline.training.config import DataConfig
from cm3d_pipeline.training.errors import TrainingDataError

logger = logging.getLogger(__name__)

_GEOMETRY = ("x", "y", "z", "length", "width", "height", "yaw")
_MAX_LISTED = 8


@dataclass(frozen=True, order=True)
class FrameRef:
    """One keyframe of one scene (`frame` is the keyframe index)."""

    scene: str
    frame: int

    @property
    def key(self) -> str:
        """The label store's / Dagster's frame key, e.g. "007"."""
        return frame_key(self.frame)

    def __str__(self) -> str:
        return f"{self.scene}/{self.key}"


@dataclass(frozen=True)
class FrameTargets:
    """Target boxes of one frame in its keyframe LiDAR frame.

    Attributes:
        boxes: (M, 9) float32 [x, y, z, length, width, height, yaw, vx, vy].
        labels: (M,) int64 indices into the detector's classes.
    """

    boxes: NDArray
    labels: NDArray

    @staticmethod
    def empty() -> "FrameTargets":
        return FrameTargets(np.zeros((0, 9), np.float32), np.zeros(0, np.int64))


@dataclass
class TargetStats:
    """What happened to the stored boxes on their way to targets (for train.json)."""

    frames: int = 0
    boxes_used: int = 0
    dropped_by_class: Counter = field(default_factory=Counter)
    dropped_few_points: int = 0
    frames_without_boxes: int = 0
    sources: Counter = field(default_factory=Counter)
    frames_failed_alone: dict[str, str] = field(default_factory=dict)  # frame -> why it has no labels

    def to_dict(self) -> dict[str, Any]:
        return {"frames": self.frames, "boxes_used": self.boxes_used, "dropped_by_class": dict(self.dropped_by_class),
                "dropped_few_points": self.dropped_few_points, "frames_without_boxes": self.frames_without_boxes,
                "sources": dict(self.sources), "frames_failed_alone": dict(self.frames_failed_alone)}

    @property
    def ground_truth_only(self) -> bool:
        """Every used box says it is ground truth (its `source` column)."""
        return self.boxes_used > 0 and set(self.sources) == {"ground_truth"}


class FrameReader:
    """Reads frames' points, poses and sample records from a folder of `<scene>.mcap` logs.

    Logs are opened on first use and kept open; the reader can be pickled into DataLoader
    workers (each reopens what it needs).

    Args:
        log_dir: the sensor-log folder (a path or URL).
        data: points source, sweeps, ego-body radius.
        labels: the label store, needed when `data.points_source` is "lidar_sweeps".
    """

    def __init__(self, log_dir: str | Path, data: DataConfig, labels: LabelStore | None = None) -> None:
        self.log_dir = as_path(log_dir)
        self.data = data
        self.labels = labels
        self._logs: dict[str, SceneLog] = {}
        if data.points_source == "lidar_sweeps" and labels is None:
            raise TrainingDataError("points_source 'lidar_sweeps' reads the label store: give the labels folder")

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_logs"] = {}
        return state

    def log(self, scene: str) -> SceneLog:
        """The scene's open log (raises TrainingDataError when the file is missing)."""
        if scene not in self._logs:
            path = self.log_dir / f"{scene}.mcap"
            if not path.is_file():
                raise TrainingDataError(f"scene {scene}: no sensor log {path}")
            log = SceneLog(path)
            if log.info.keyframes_only and self.data.num_sweeps > 1:
                logger.warning("scene %s lists no sweeps between its keyframes: training reads each keyframe's own LiDAR "
                               "(data.num_sweeps %d would accumulate keyframes 0.5 s apart)", scene, self.data.num_sweeps)
            self._logs[scene] = log
        return self._logs[scene]

    def frames(self, scene: str) -> list[FrameRef]:
        """Every keyframe of a scene."""
        return [FrameRef(scene, i) for i in range(self.log(scene).num_keyframes)]

    def pose(self, ref: FrameRef) -> NDArray:
        """(4, 4) T_global_from_lidar at the keyframe's LiDAR time."""
        log = self.log(ref.scene)
        return self._ego_pose(log, ref) @ log.T_ego_from_lidar

    def sample(self, ref: FrameRef) -> SampleRecord:
        """The frame as an evaluation sample (token, time, ego position), as `cm3d export` names it."""
        log = self.log(ref.scene)
        kf = log.info.keyframes[self._check_index(log, ref)]
        ego = self._ego_pose(log, ref)[:3, 3]
        return SampleRecord(token=kf.token, scene=ref.scene, frame=ref.frame, timestamp_ns=kf.lidar_timestamp_ns,
                            ego_translation=(float(ego[0]), float(ego[1]), float(ego[2])))

    def points(self, ref: FrameRef) -> NDArray:
        """(N, 5) float32 x, y, z (keyframe LiDAR frame), intensity, time lag s.

        From the log: the keyframe's sweep and `data.num_sweeps - 1` past ones; the keyframe's
        alone from a log whose only sweeps are its keyframes (`SceneInfo.keyframes_only`)."""
        if self.data.points_source == "lidar_sweeps" and self.labels is not None:
            if self.labels.find("lidar_sweeps", ref.scene, ref.key) is None:
                raise TrainingDataError(f"frame {ref}: no stored lidar_sweeps under {self.labels.root}; materialize it "
                                        "or train with points_source 'log'")
            pts = np.asarray(self.labels.read("lidar_sweeps", ref.scene, ref.key), dtype=np.float32)
            if pts.ndim != 2 or pts.shape[1] != 5:
                raise TrainingDataError(f"frame {ref}: stored lidar_sweeps have shape {pts.shape}, expected (N, 5)")
            return pts
        log = self.log(ref.scene)
        num_sweeps = 1 if log.info.keyframes_only else self.data.num_sweeps  # an extract's keyframes are 0.5 s apart
        sweeps = log.sweeps(self._check_index(log, ref), num_sweeps, "past")
        return accumulate_sweeps(sweeps, log.T_ego_from_lidar, ego_radius_m=self.data.ego_radius_m)

    def close(self) -> None:
        for log in self._logs.values():
            log.close()
        self._logs.clear()

    def _check_index(self, log: SceneLog, ref: FrameRef) -> int:
        if not 0 <= ref.frame < log.num_keyframes:
            raise TrainingDataError(f"frame {ref}: scene {ref.scene} has {log.num_keyframes} keyframes")
        return ref.frame

    def _ego_pose(self, log: SceneLog, ref: FrameRef) -> NDArray:
        kf = log.info.keyframes[self._check_index(log, ref)]
        if kf.ego_pose is not None:
            p = np.asarray(kf.ego_pose, dtype=np.float64)
            return make_transform(p[3:7], p[:3])
        return np.asarray(log.sweeps(ref.frame, 1)[0].T_global_from_ego)


def check_box_table(table: Any, where: str) -> pa.Table:
    """Raise TrainingDataError unless `table` is a box table with finite geometry and positive sizes."""
    if not isinstance(table, pa.Table):
        raise TrainingDataError(f"{where}: stored value is a {type(table).__name__}, not a box table")
    missing = [c for c in _GEOMETRY + ("class",) if c not in table.column_names]
    if missing:
        raise TrainingDataError(f"{where}: not a box table (columns missing: {', '.join(missing)})")
    for name in _GEOMETRY:
        col = table.column(name).to_numpy(zero_copy_only=False).astype(np.float64)
        bad = np.flatnonzero(~np.isfinite(col))
        if len(bad):
            raise TrainingDataError(f"{where}: box {int(bad[0])} has {name}={col[bad[0]]} (not finite)")
        if name in ("length", "width", "height"):
            bad = np.flatnonzero(col <= 0)
            if len(bad):
                raise TrainingDataError(f"{where}: box {int(bad[0])} has {name}={col[bad[0]]} (sizes must be > 0)")
    return table


def boxes_to_lidar(table: pa.Table, T_global_from_lidar: NDArray) -> NDArray:
    """(M, 9) float32 boxes of a global-frame box table in a LiDAR frame.

    The heading and the velocity are rotated as vectors and projected on the LiDAR's xy plane,
    so a sensor with a small tilt still gets the right yaw.
    """
    T = invert_transform(T_global_from_lidar)
    col = {c: table.column(c).to_numpy(zero_copy_only=False).astype(np.float64) for c in _GEOMETRY + ("vx", "vy")
           if c in table.column_names}
    n = table.num_rows
    centre = np.stack([col["x"], col["y"], col["z"]], 1) @ T[:3, :3].T + T[:3, 3]
    heading = np.stack([np.cos(col["yaw"]), np.sin(col["yaw"]), np.zeros(n)], 1) @ T[:3, :3].T
    vel = np.stack([col.get("vx", np.zeros(n)), col.get("vy", np.zeros(n)), np.zeros(n)], 1) @ T[:3, :3].T
    out = np.column_stack([centre, col["length"], col["width"], col["height"],
                           np.arctan2(heading[:, 1], heading[:, 0]), vel[:, 0], vel[:, 1]])
    return out.astype(np.float32)


def boxes_from_lidar(boxes: NDArray, T_global_from_lidar: NDArray) -> NDArray:
    """Inverse of boxes_to_lidar on the (M, 9) layout: boxes in the global frame (float64)."""
    T = np.asarray(T_global_from_lidar, dtype=np.float64)
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 9)
    n = len(b)
    centre = b[:, :3] @ T[:3, :3].T + T[:3, 3]
    heading = np.stack([np.cos(b[:, 6]), np.sin(b[:, 6]), np.zeros(n)], 1) @ T[:3, :3].T
    vel = np.stack([b[:, 7], b[:, 8], np.zeros(n)], 1) @ T[:3, :3].T
    return np.column_stack([centre, b[:, 3:6], np.arctan2(heading[:, 1], heading[:, 0]), vel[:, :2]])


def stored_box_assets(store: LabelStore) -> list[str]:
    """Assets in the label store that hold per-frame box tables (Parquet files)."""
    out = []
    for asset in store.assets():
        scenes = store.scenes(asset)
        if scenes and any(e.path.suffix == ".parquet" and e.path.stem != "scene" for e in list_dir(store.root / asset / scenes[0])):
            out.append(asset)
    return out


def training_frames(store: LabelStore, asset: str, reader: FrameReader, scenes: Sequence[str] | None = None) -> list[FrameRef]:
    """Every keyframe of the chosen scenes (default: every scene the asset has), checked to have targets.

    Raises:
        TrainingDataError: the asset has nothing stored, a scene has no log, or frames lack targets.
    """
    available = store.scenes(asset)
    if not available:
        assets = stored_box_assets(store)
        raise TrainingDataError(f"target asset {asset!r}: nothing stored under {store.root / asset}; box assets stored in "
                                f"{store.root}: {', '.join(assets) if assets else 'none'}")
    chosen = list(scenes) if scenes else available
    frames: list[FrameRef] = []
    missing: list[FrameRef] = []
    for scene in chosen:
        for ref in reader.frames(scene):
            (frames if store.find(asset, scene, ref.key) is not None else missing).append(ref)
    if missing:
        listed = ", ".join(str(r) for r in missing[:_MAX_LISTED]) + (" ..." if len(missing) > _MAX_LISTED else "")
        raise TrainingDataError(f"target asset {asset!r}: {len(missing)} frames have no stored boxes ({listed}); "
                                "materialize them or choose other scenes")
    return frames


def load_targets(
    store: LabelStore, asset: str, frames: Iterable[FrameRef], reader: FrameReader, classes: Sequence[str],
    min_box_points: int = 1,
) -> tuple[dict[FrameRef, FrameTargets], TargetStats]:
    """Read, validate and convert every frame's target boxes; classes outside `classes` are dropped.

    Raises:
        TrainingDataError: a frame has no stored table, or a box has a non-finite or
            non-positive field (the message names the frame, the box and the field).
    """
    index = {name: i for i, name in enumerate(classes)}
    stats = TargetStats()
    out: dict[FrameRef, FrameTargets] = {}
    for ref in frames:
        where = f"target asset {asset!r}, frame {ref}"
        if store.find(asset, ref.scene, ref.key) is None:
            raise TrainingDataError(f"{where}: no stored boxes")
        value = store.read(asset, ref.scene, ref.key)
        if isinstance(value, FrameFailure):  # failed alone when labeled: left out of training
            stats.frames_failed_alone[str(ref)] = value.line
            continue
        table = check_box_table(value, where)
        names = table.column("class").to_pylist()
        known = np.array([n in index for n in names], dtype=bool)
        stats.dropped_by_class.update(n for n, k in zip(names, known) if not k)
        points = (table.column("num_points").to_numpy(zero_copy_only=False) if "num_points" in table.column_names
                  else np.full(table.num_rows, -1))
        few = (points >= 0) & (points < min_box_points) & known
        stats.dropped_few_points += int(few.sum())
        keep = np.flatnonzero(known & ~few)
        table = table.take(pa.array(keep, type=pa.int64()))
        boxes = boxes_to_lidar(table, reader.pose(ref)) if table.num_rows else np.zeros((0, 9), np.float32)
        labels = np.array([index[n] for n in table.column("class").to_pylist()], dtype=np.int64)
        if "source" in table.column_names:
            stats.sources.update(table.column("source").to_pylist())
        out[ref] = FrameTargets(boxes, labels)
        stats.frames += 1
        stats.boxes_used += len(labels)
        stats.frames_without_boxes += int(len(labels) == 0)
    return out, stats
