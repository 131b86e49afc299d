"""Unit tests of the importers' shared frame, pose, attribute and lane helpers, and of the CLI."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest

from cm3d_pipeline.errors import DatasetError
from cm3d_pipeline.geometry import make_transform, matrix_to_quat, yaw_to_quat
from cm3d_pipeline.commands import import_logs as command
from cm3d_pipeline.importers._av2_map import centreline, resample
from cm3d_pipeline.errors import Cm3dError
from cm3d_pipeline.importers._common import (
    attributes_from_motion, heading_in_parent, lift_horizontal, log_path, safe_scene_name, seconds_to_ns,
)
from cm3d_pipeline.importers._poses import PoseTable


def _tilted(yaw: float, roll_deg: float, pitch_deg: float) -> np.ndarray:
    r, p = np.radians(roll_deg), np.radians(pitch_deg)
    Rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    Ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    return make_transform(yaw_to_quat(yaw), np.zeros(3))[:3, :3] @ Ry @ Rx


def test_lift_horizontal_inverts_rotate_and_drop_z() -> None:
    R = _tilted(0.7, 2.0, -3.0)  # parent_from_child
    v_parent = np.array([[1.5, -0.5, 0.0], [0.0, 2.0, 0.0]])
    xy_child = (v_parent @ R)[:, :2]  # R.T @ v, z dropped (what mmdet3d stores)
    np.testing.assert_allclose(lift_horizontal(R, xy_child), v_parent[:, :2], atol=1e-12)
    np.testing.assert_allclose(lift_horizontal(np.eye(3), [[3.0, 4.0]]), [[3.0, 4.0]])


def test_heading_in_parent_of_upright_child_boxes() -> None:
    np.testing.assert_allclose(heading_in_parent(_tilted(0.5, 0, 0), [0.25]), [0.75])
    tilted = heading_in_parent(_tilted(0.5, 2.0, 3.0), [0.25])
    assert abs(tilted[0] - 0.75) < 2e-3  # a few degrees of tilt move the heading by second order only


def test_pose_table_exact_interpolated_and_out_of_range() -> None:
    q = np.array([matrix_to_quat(make_transform(yaw_to_quat(y), np.zeros(3))[:3, :3]) for y in (0.0, 0.2)])
    table = PoseTable(np.array([2_000, 1_000]), q[::-1], np.array([[2.0, 0, 0], [0.0, 0, 0]]), source="poses",
                      max_gap_ns=100)
    np.testing.assert_allclose(table.at(1_000)[:3, 3], [0, 0, 0])
    mid = table.at(1_500)
    np.testing.assert_allclose(mid[:3, 3], [1.0, 0, 0])
    assert np.arctan2(mid[1, 0], mid[0, 0]) == pytest.approx(0.1)
    assert table.at([1_000, 2_000, 2_050]).shape == (3, 4, 4)
    with pytest.raises(DatasetError, match="poses: no ego pose near 5000 ns"):
        table.at(5_000)


def test_attributes_from_motion() -> None:
    got = attributes_from_motion(["car", "car", "pedestrian", "bicycle", "traffic_cone", "car"],
                                 np.array([3.0, 0.1, 1.0, 0.0, 5.0, np.nan]))
    assert got == ["vehicle.moving", "vehicle.parked", "pedestrian.moving", "cycle.without_rider", "", "vehicle.parked"]


def test_seconds_to_ns_keeps_microseconds() -> None:
    assert seconds_to_ns(1532402927.647951) == 1532402927647951000


def test_scene_names_are_partition_keys(tmp_path: Path) -> None:
    assert safe_scene_name("n015-2018-07-24-11-22-45+0800") == "n015-2018-07-24-11-22-45_0800"
    assert log_path(tmp_path, "scene-0061") == tmp_path / "scene-0061.mcap"
    for bad in ("a/b", ".hidden", "x|y", ""):
        with pytest.raises(Cm3dError, match="is not valid"):
            log_path(tmp_path, bad)


def test_av2_centreline_is_the_mean_of_resampled_boundaries() -> None:
    left = np.array([[0.0, 2.0, 0.0], [10.0, 2.0, 0.0]])
    right = np.array([[0.0, -2.0, 1.0], [4.0, -2.0, 1.0], [10.0, -2.0, 1.0]])  # uneven spacing
    c = centreline(left, right)
    assert len(c) == 21
    np.testing.assert_allclose(c[:, 1:], np.tile([0.0, 0.5], (21, 1)))
    np.testing.assert_allclose(c[:, 0], np.linspace(0, 10, 21))
    np.testing.assert_allclose(resample(left, 3)[:, 0], [0, 5, 10])


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cm3d import")
    command.add_arguments(parser)
    return parser


def test_cli_parses_each_format() -> None:
    args = _parser().parse_args(["av2", "SRC", "--out", "LOGS", "--keyframe-every", "5", "--overwrite"])
    assert (args.import_format, args.src, args.out, args.keyframe_every, args.overwrite) == ("av2", Path("SRC"), Path("LOGS"), 5, True)
    args = _parser().parse_args(["nuscenes", "ROOT", "--out", "LOGS", "--scenes", "scene-0061, scene-0103"])
    assert args.scenes == ["scene-0061", "scene-0103"] and args.version is None and not args.no_map  # None: the only table folder
    with pytest.raises(SystemExit):
        _parser().parse_args(["av2", "SRC", "--out", "LOGS", "--keyframe-every", "0"])
    with pytest.raises(SystemExit):
        _parser().parse_args(["nusc-sample", "SRC"])  # --out is required


def test_cli_run_prints_each_log(nusc_sample_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    args = _parser().parse_args(["nusc-sample", str(nusc_sample_dir), "--out", str(tmp_path), "--scene-name", "scene-0061"])
    assert command.run(args) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith(f"{tmp_path / 'scene-0061.mcap'}: scene scene-0061, 1 keyframes, 1 sweeps, 6 images, 68 boxes")
