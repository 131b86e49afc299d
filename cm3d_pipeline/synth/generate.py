"""Build seeded synthetic worlds and write them as cm3d MCAP sensor logs.

`build_scene` draws the world (no sensors, fast); `write_scene` simulates the sensors and
writes the log: every sweep (LiDAR points, ring, ego pose), and at every keyframe the six
camera images (JPEG) with their instance-id images (16-bit PNG), the ground truth
(BOX_SCHEMA rows) and the keyframe record. Everything is a function of (config, seed, name):
the same inputs give the same log, byte for byte.

Random streams: the world uses `default_rng(seed)`; the sensors use independent streams
`default_rng([seed, stream, index])` (ground texture, sweep i, image noise), so changing
e.g. the image size does not move a single LiDAR point.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import cv2
import numpy as np

from cm3d_pipeline.errors import Cm3dError
from cm3d_pipeline.sensors.writer import SceneLogWriter
from cm3d_pipeline.synth.annotations import keyframe_annotations
from cm3d_pipeline.synth.config import SynthConfig
from cm3d_pipeline.synth.ground import GroundRaster, build_ground
from cm3d_pipeline.synth.lidar import simulate_sweep
from cm3d_pipeline.synth.placement import Placer
from cm3d_pipeline.synth.population import choose_ego, populate
from cm3d_pipeline.synth.render import CameraRenderer
from cm3d_pipeline.synth.rig import camera_infos, ego_body_box
from cm3d_pipeline.synth.roads import build_network
from cm3d_pipeline.synth.statics import build_statics
from cm3d_pipeline.synth.world import BoxArrays, SyntheticScene

log = logging.getLogger(__name__)

DATASET = "synthetic"
_GROUND_STREAM, _SWEEP_STREAM, _IMAGE_STREAM = 1, 2, 3


def scene_name(index: int) -> str:
    """Name of the index-th generated scene, e.g. "synth-0003"."""
    return f"synth-{index:04d}"


def scene_seed(seed: int, index: int) -> int:
    """The world seed of scene `index` of a run seeded with `seed` (distinct for every pair)."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1, dtype=np.uint32)[0])


def keyframe_token(name: str, index: int) -> str:
    """The sample token of keyframe `index` of scene `name`, e.g. "synth-0000-kf03"."""
    return f"{name}-kf{index:02d}"


def build_scene(config: SynthConfig, seed: int, name: str) -> SyntheticScene:
    """Draw a world: road network, ego route, clutter and objects (no sensor simulation).

    Args:
        config: generator configuration.
        seed: non-negative integer; the same (config, seed, name) always gives the same world.
        name: scene name, also the prefix of every track id.

    Raises:
        Cm3dError: a negative seed or an empty name.
    """
    if int(seed) < 0:
        raise Cm3dError(f"synthetic scene {name!r}: seed must be >= 0, got {seed}")
    if not name:
        raise Cm3dError("synthetic scene: the name must not be empty")
    rng = np.random.default_rng(int(seed))
    network = build_network(config.road, rng)
    ego = choose_ego(network, config, rng)
    placer = Placer(name, config, ego, rng)
    statics = build_statics(network, placer.occupancy, rng)
    populate(placer, network)
    azimuth = rng.uniform(-np.pi, np.pi)
    elevation = np.radians(rng.uniform(30.0, 65.0))
    sun = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    return SyntheticScene(name, int(seed), config, network, tuple(placer.tracks), tuple(statics), ego, sun)


def sensor_boxes(scene: SyntheticScene, timestamp_ns: int, with_ego_body: bool) -> BoxArrays:
    """Surface boxes at a time, plus the ego's cabin for the LiDAR when enabled."""
    boxes = scene.surface_boxes(timestamp_ns)
    if with_ego_body:
        boxes = BoxArrays.concat([boxes, ego_body_box(scene.ego_pose(timestamp_ns))])
    return boxes


def _encode(image: np.ndarray, instances: np.ndarray, quality: int) -> tuple[bytes, bytes]:
    ok_jpg, jpg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    ok_png, png = cv2.imencode(".png", instances, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not (ok_jpg and ok_png):
        raise Cm3dError("OpenCV failed to encode a synthetic image")
    return jpg.tobytes(), png.tobytes()


def _write_cameras(writer: SceneLogWriter, scene: SyntheticScene, renderers: list[CameraRenderer], keyframe: int,
                   lidar_ns: int) -> dict[str, int | None]:
    cfg = scene.config
    times: dict[str, int | None] = {}
    for c, renderer in enumerate(renderers):
        t = lidar_ns + cfg.timing.camera_offset_ns(c)
        pose = scene.ego_pose(t)
        image, instances = renderer.render(pose, scene.surface_boxes(t))
        rng = np.random.default_rng([scene.seed, _IMAGE_STREAM, keyframe, c])
        noise = rng.integers(-3, 4, size=image.shape[:2], dtype=np.int16)[..., None]
        image = np.clip(image.astype(np.int16) + noise, 0, 255).astype(np.uint8)
        jpg, png = _encode(image, instances, cfg.camera.jpeg_quality)
        writer.write_camera(renderer.info.name, t, pose, jpg, "jpeg", instances_png=png)
        times[renderer.info.name] = t
    return times


def write_scene(scene: SyntheticScene, path: str | Path, *, overwrite: bool = False,
                ground: GroundRaster | None = None) -> Path:
    """Simulate the sensors of a built world and write its MCAP log.

    Args:
        scene: from `build_scene`.
        path: the target .mcap file (written atomically).
        overwrite: replace an existing file.
        ground: the scene's ground raster when the caller already built it (else built here).

    Returns:
        The path written.
    """
    cfg = scene.config
    started = time.perf_counter()
    ground = ground if ground is not None else build_ground(scene.network, np.random.default_rng([scene.seed, _GROUND_STREAM]))
    cameras = camera_infos(cfg.camera)
    renderers = [CameraRenderer(info, cfg.camera, ground, scene.sun_dir) for info in cameras]
    T_ego_from_lidar = cfg.lidar.T_ego_from_lidar
    keyframes = {i: k for k, i in enumerate(cfg.timing.keyframe_sweep_indices)}
    n_points = 0
    description = f"cm3d synthetic scene, seed {scene.seed}, {len(scene.tracks)} objects"
    with SceneLogWriter(path, scene_name=scene.name, dataset=DATASET, cameras=cameras, T_ego_from_lidar=T_ego_from_lidar,
                        description=description, overwrite=overwrite) as writer:
        writer.write_map(scene.network.lane_records(), scene.sweep_times_ns[0])
        for i, t in enumerate(scene.sweep_times_ns):
            pose = scene.ego_pose(t)
            sweep = simulate_sweep(cfg.lidar, pose @ T_ego_from_lidar, sensor_boxes(scene, t, cfg.lidar.ego_body), ground,
                                   np.random.default_rng([scene.seed, _SWEEP_STREAM, i]))
            writer.write_sweep(t, sweep.points, pose, ring=sweep.ring)
            n_points += len(sweep.points)
            if i not in keyframes:
                continue
            k = keyframes[i]
            camera_times = _write_cameras(writer, scene, renderers, k, t)
            writer.write_annotations(t, keyframe_annotations(scene, k, t, sweep.points, pose, T_ego_from_lidar))
            writer.add_keyframe(keyframe_token(scene.name, k), t, camera_times)
    elapsed = time.perf_counter() - started
    n_sweeps = len(scene.sweep_times_ns)
    log.info("%s: %d sweeps (%d points each on average), %d images, %d objects in %.1f s -> %s", scene.name, n_sweeps,
             n_points // max(n_sweeps, 1), len(keyframes) * len(cameras), len(scene.tracks), elapsed, path)
    return Path(path)


def generate_scene(path: str | Path, config: SynthConfig | None = None, seed: int = 0, name: str | None = None, *,
                   overwrite: bool = False) -> Path:
    """Build and write one scene; `name` defaults to the file's stem."""
    path = Path(path)
    scene = build_scene(config or SynthConfig(), seed, name or path.stem)
    return write_scene(scene, path, overwrite=overwrite)


def generate_scenes(out_dir: str | Path, num_scenes: int, seed: int = 0, config: SynthConfig | None = None, *,
                    overwrite: bool = False) -> list[Path]:
    """Write scenes "synth-0000" ... into `out_dir` as <name>.mcap; scene i uses `scene_seed(seed, i)`.

    Raises:
        Cm3dError: num_scenes < 1, or a log exists and overwrite is False (checked before writing any).
    """
    if num_scenes < 1:
        raise Cm3dError(f"generate_scenes: num_scenes must be >= 1, got {num_scenes}")
    out_dir = Path(out_dir)
    names = [scene_name(i) for i in range(num_scenes)]
    existing = [out_dir / f"{n}.mcap" for n in names if (out_dir / f"{n}.mcap").exists()]
    if existing and not overwrite:
        raise Cm3dError(f"{existing[0]}: a sensor log already exists (pass overwrite to replace it)")
    config = config or SynthConfig()
    paths = []
    for i, name in enumerate(names):
        log.info("generating %s (%d of %d)", name, i + 1, num_scenes)
        paths.append(generate_scene(out_dir / f"{name}.mcap", config, scene_seed(seed, i), name, overwrite=overwrite))
    return paths
