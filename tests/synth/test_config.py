"""SynthConfig: defaults, derived values, dict round trip, validation."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cm3d_pipeline.errors import Cm3dError
from cm3d_pipeline.synth.config import LidarConfig, SynthConfig, SynthConfigError, TimingConfig


def test_default_timing_is_nuscenes_like() -> None:
    timing = SynthConfig().timing
    assert timing.sweep_period_ns == 100_000_000
    assert timing.num_sweeps == 5 * 5 + 1 + 2 * 2
    assert timing.keyframe_sweep_indices == (2, 7, 12, 17, 22, 27)
    times = np.array(timing.sweep_times_ns)
    assert np.all(np.diff(times) == 100_000_000)


def test_derived_values_follow_the_knobs() -> None:
    cfg = SynthConfig().with_overrides(num_keyframes=3, image_width=400, image_height=225)
    assert cfg.timing.num_keyframes == 3 and cfg.camera.image_width == 400 and cfg.camera.image_height == 225
    front = cfg.camera.rig[0]
    assert cfg.camera.focal_px(front) == pytest.approx(1266.4 / 4)
    lidar = LidarConfig(num_beams=16, elevation_min_deg=-20, elevation_max_deg=10)
    assert np.degrees(lidar.elevations_rad[[0, -1]]) == pytest.approx([-20, 10])
    T = lidar.T_ego_from_lidar
    assert T[:3, 3] == pytest.approx([0.94, 0.0, 1.84])
    assert T[:3, 0] == pytest.approx([0.0, -1.0, 0.0], abs=1e-12)  # LiDAR x points to the ego's right


def test_dict_round_trip_through_json() -> None:
    cfg = SynthConfig(timing=TimingConfig(num_keyframes=4, camera_stagger_ms=3.0), annotation_margin_m=0.06)
    data = json.loads(json.dumps(cfg.to_dict()))
    assert data["derived"]["num_sweeps"] == 3 * 5 + 1 + 4
    assert SynthConfig.from_dict(data) == cfg


@pytest.mark.parametrize(
    "build",
    [
        lambda: TimingConfig(num_keyframes=0),
        lambda: LidarConfig(azimuth_steps=3),
        lambda: SynthConfig().with_overrides(image_width=8),
        lambda: SynthConfig(timing=TimingConfig(camera_stagger_ms=30.0)),  # 6 cameras do not fit in 100 ms
        lambda: SynthConfig(lidar=LidarConfig(range_noise_std_m=0.05)),  # noise would push points out of boxes
        lambda: SynthConfig.from_dict({"timing": {"num_keyframe": 3}}),
    ],
)
def test_bad_values_raise_a_config_error(build) -> None:
    with pytest.raises(SynthConfigError) as info:
        build()
    assert isinstance(info.value, Cm3dError)
