"""Sweep accumulation, exact chunked medoid, shape priors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cm3d_pipeline.errors import Cm3dError
from cm3d_pipeline.geometry import invert_transform, make_transform, yaw_to_quat
from cm3d_pipeline.labeling.accumulate import accumulate_sweeps, keyframe_points, lidar_to_global, sweeps_accumulated
from cm3d_pipeline.labeling.config import LabelingConfigError, SweepConfig
from cm3d_pipeline.labeling.medoid import medoid_index, medoid_index_dense, subsample_indices
from cm3d_pipeline.labeling.priors import ShapePriorError, load_shape_priors
from cm3d_pipeline.sensors.reader import SceneLog
from cm3d_pipeline.sensors.records import LidarSweep
from cm3d_pipeline.synth.config import SynthConfig
from cm3d_pipeline.synth.generate import generate_scene
from tests.tiny_logs import keyframes_only

T_EGO_FROM_LIDAR = make_transform(yaw_to_quat(np.pi / 2), [0.9, 0.0, 1.8])


def _sweep(t_ns: int, pose, world_points: np.ndarray) -> LidarSweep:
    """A sweep that sees the given global points from ego pose `pose`."""
    T_lidar_from_global = invert_transform(pose @ T_EGO_FROM_LIDAR)
    local = world_points @ T_lidar_from_global[:3, :3].T + T_lidar_from_global[:3, 3]
    pts = np.concatenate([local, np.full((len(local), 1), 7.0)], 1).astype(np.float32)
    return LidarSweep(t_ns, pts, pose)


def test_static_points_land_on_each_other_and_carry_time_lag() -> None:
    world = np.array([[110.0, 205.0, 0.5], [95.0, 190.0, 1.0]])
    poses = [make_transform(yaw_to_quat(0.3 - 0.1 * k), [100.0 - 2 * k, 200.0 - k, 0.0]) for k in range(3)]
    sweeps = [_sweep(1_000_000_000 - k * 50_000_000, poses[k], world) for k in range(3)]
    out = accumulate_sweeps(sweeps, T_EGO_FROM_LIDAR, ego_radius_m=0.0)
    assert out.shape == (6, 5) and out.dtype == np.float32
    key_frame = out[:2, :3]
    for k in range(1, 3):
        np.testing.assert_allclose(out[2 * k:2 * k + 2, :3], key_frame, atol=1e-4)
    np.testing.assert_allclose(out[:, 4], [0, 0, 0.05, 0.05, 0.1, 0.1], atol=1e-9)
    np.testing.assert_allclose(lidar_to_global(out, poses[0] @ T_EGO_FROM_LIDAR), np.tile(world, (3, 1)), atol=1e-3)
    assert np.all(out[:, 3] == 7.0)


def test_sweeps_older_than_the_max_lag_are_not_accumulated(synth_log, tmp_path) -> None:
    """10 Hz sweeps: the default three (0, 0.1, 0.2 s back). A log whose only sweeps are its 2 Hz
    keyframes (an extract without sweep files): the keyframe alone, unless max_lag_s allows 1 s."""
    default = SweepConfig()
    with SceneLog(synth_log) as log:
        assert sweeps_accumulated(log, default) == 3
        np.testing.assert_allclose(np.unique(keyframe_points(log, 1, default)[:, 4]), [0.0, 0.1, 0.2], atol=1e-6)
        assert sweeps_accumulated(log, SweepConfig(max_lag_s=0.15)) == 2
    cfg = keyframes_only(SynthConfig().with_overrides(num_keyframes=3, image_width=320, image_height=180))
    path = generate_scene(tmp_path / "keyframes-only.mcap", cfg, 3, "keyframes-only")
    with SceneLog(path) as log:
        assert sweeps_accumulated(log, default) == 1
        assert np.all(keyframe_points(log, 2, default)[:, 4] == 0.0)
        wide = SweepConfig(max_lag_s=1.5)
        assert sweeps_accumulated(log, wide) == 3
        np.testing.assert_allclose(np.unique(keyframe_points(log, 2, wide)[:, 4]), [0.0, 0.5, 1.0], atol=1e-6)
    with pytest.raises(LabelingConfigError, match="sweeps.max_lag_s"):
        SweepConfig(max_lag_s=-0.1)


def test_ego_body_points_are_dropped_per_sweep() -> None:
    pts = np.array([[0.5, -0.5, 0.0, 1], [1.4, 1.4, 0, 1], [1.6, 0.0, 0, 1], [0.0, -3.0, 0, 1]], np.float32)
    out = accumulate_sweeps([LidarSweep(0, pts, np.eye(4))], np.eye(4), ego_radius_m=1.5)
    np.testing.assert_allclose(out[:, :2], [[1.6, 0.0], [0.0, -3.0]])


def test_accumulate_rejects_empty_input() -> None:
    with pytest.raises(Cm3dError, match="no sweeps"):
        accumulate_sweeps([], np.eye(4))


@pytest.mark.parametrize("n, dim, chunk", [(1, 3, 4), (2, 3, 1), (7, 2, 3), (300, 3, 64), (1000, 3, 1024)])
def test_medoid_matches_dense_reference(n: int, dim: int, chunk: int) -> None:
    rng = np.random.default_rng(n)
    pts = rng.normal(size=(n, dim)) * [3.0, 1.0, 0.5][:dim] + 500.0  # far from the origin: centring matters
    assert medoid_index(pts, chunk_rows=chunk) == medoid_index_dense(pts)


def test_near_ties_are_settled_in_float64() -> None:
    """Points on a ring are (nearly) tied: the float32 sums alone pick another point for most rings, the
    medoid is the float64 one's (as SciPy's cdist has it)."""
    from scipy.spatial.distance import cdist

    from cm3d_pipeline.labeling.medoid import _distance_sums

    float32_differs = 0
    for angle in np.linspace(0.0, 1.0, 25):
        turns = angle + np.arange(8) * 2 * np.pi / 8
        ring = np.c_[1.7 * np.cos(turns) + 300.3, 1.7 * np.sin(turns) + 200.7, np.full(8, 1.1)]
        exact = int(np.argmin(cdist(ring, ring).sum(axis=1)))
        assert medoid_index(ring) == exact
        centred = (ring - ring.mean(axis=0)).astype(np.float32)
        float32_differs += int(np.argmin(_distance_sums(centred, centred))) != exact
    assert float32_differs >= 10
    # one point many times over: every point a candidate, settled block by block, the first one wins
    assert medoid_index(np.tile([[300.3, 200.7, 1.1]], (5000, 1)), chunk_rows=64) == 0


def test_medoid_of_known_set() -> None:
    pts = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [10, 0, 0]])
    assert medoid_index(pts) == 1  # sums 13, 11, 11, 27: the first minimum wins
    pts = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [10, 0, 0]])
    assert medoid_index(pts) == 2


def test_medoid_subsample_is_deterministic_and_bounded() -> None:
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(5000, 3))
    idx = subsample_indices(5000, 256, seed=3)
    assert len(idx) == 256 and np.array_equal(idx, subsample_indices(5000, 256, seed=3)) and np.all(np.diff(idx) > 0)
    a = medoid_index(pts, max_points=256, seed=3)
    assert a == medoid_index(pts, max_points=256, seed=3) and a in set(idx.tolist())
    # The subsample's medoid is still near the true one (within a few cm for a unit Gaussian).
    assert np.linalg.norm(pts[a] - pts[medoid_index(pts)]) < 0.3


def test_medoid_rejects_bad_input() -> None:
    with pytest.raises(Cm3dError, match="empty"):
        medoid_index(np.zeros((0, 3)))
    with pytest.raises(Cm3dError, match="NaN"):
        medoid_index(np.array([[0.0, np.nan, 0.0], [1.0, 1.0, 1.0]]))


def test_shape_prior_tables() -> None:
    llm, mean = load_shape_priors("llm"), load_shape_priors("dataset_mean")
    np.testing.assert_allclose(llm.lwh(["car", "pedestrian"]), [[4.5, 1.8, 1.4], [0.7, 0.4, 1.7]])
    np.testing.assert_allclose(mean.lwh(["barrier"]), [[2.32, 0.60, 1.06]])
    with pytest.raises(ShapePriorError, match="no prior"):
        llm.lwh(["object"])


def test_shape_prior_file_errors(tmp_path) -> None:
    bad = tmp_path / "p.json"
    bad.write_text(json.dumps({"priors": {"car": [1, 2, 3]}}))
    with pytest.raises(ShapePriorError, match="lacks classes"):
        load_shape_priors(bad)
    with pytest.raises(ShapePriorError, match="cannot be read"):
        load_shape_priors(tmp_path / "missing.json")
