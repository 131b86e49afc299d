"""The label store writes atomically and round-trips every value type it accepts."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cm3d_pipeline.boxes import boxes_table, empty_boxes
from cm3d_pipeline.labelstore import LabelStore, LabelStoreError


def test_round_trip_each_type(tmp_path: Path) -> None:
    store = LabelStore(tmp_path)
    table = boxes_table({"x": [1.0], "y": [2.0], "z": [3.0], "length": [4.0], "width": [2.0], "height": [1.5], "yaw": [0.2], "class": ["car"]})
    store.write("boxes", table, scene="s", frame="000")
    store.write("boxes", empty_boxes(), scene="s", frame="001")
    store.write("manifest", {"num_keyframes": 2, "np": np.int64(3)}, scene="s")
    store.write("grid", np.arange(6, dtype=np.float32).reshape(2, 3), scene="s", frame="000")
    store.write("blob", b"\x00\x01", scene=None)
    assert store.read("boxes", "s", "000").equals(table)
    assert store.read("boxes", "s", "001").num_rows == 0
    assert store.read("manifest", "s") == {"num_keyframes": 2, "np": 3}
    np.testing.assert_array_equal(store.read("grid", "s", "000"), np.arange(6).reshape(2, 3))
    assert store.read("blob") == b"\x00\x01"
    assert store.frames("boxes", "s") == ["000", "001"] and store.scenes("boxes") == ["s"]


def test_type_change_replaces_the_old_file(tmp_path: Path) -> None:
    store = LabelStore(tmp_path)
    store.write("a", {"v": 1}, scene="s", frame="000")
    store.write("a", np.zeros(2), scene="s", frame="000")
    assert sorted(p.name for p in (tmp_path / "a" / "s").iterdir()) == ["000.npy"]


def test_failed_write_keeps_previous_value_and_leaves_no_temp(tmp_path: Path) -> None:
    store = LabelStore(tmp_path)
    store.write("a", {"v": 1}, scene="s", frame="000")
    with pytest.raises(TypeError):
        store.write("a", {"v": object()}, scene="s", frame="000")
    assert store.read("a", "s", "000") == {"v": 1}
    assert [p.name for p in (tmp_path / "a" / "s").iterdir()] == ["000.json"]


def test_missing_and_unsupported_values_name_the_asset(tmp_path: Path) -> None:
    store = LabelStore(tmp_path)
    with pytest.raises(LabelStoreError, match="asset boxes, scene s, frame 003: nothing stored"):
        store.read("boxes", "s", "003")
    with pytest.raises(LabelStoreError, match="asset x: cannot store a set"):
        store.write("x", {1, 2}, scene="s")


@pytest.mark.parametrize("scene", ["..", "../elsewhere", "a/b", "a|b", "/abs", "x" * 200, ""])
def test_scene_and_frame_names_never_build_a_path_outside_the_store(tmp_path: Path, scene: str) -> None:
    store = LabelStore(tmp_path / "labels")
    with pytest.raises(LabelStoreError, match="cannot name a label-store file"):
        store.write("frame_cuboids", {"x": 1}, scene=scene or None, frame="000" if scene else "..")
    with pytest.raises(LabelStoreError, match="cannot name a label-store file"):
        store.read("frame_cuboids", scene=scene or "ok", frame=scene or "..")
    assert not any(p.is_file() for p in tmp_path.rglob("*"))


@pytest.mark.parametrize("name", ["..", "../../etc", "a/b", "a|b", "/abs", "x" * 200])
def test_every_command_that_takes_a_scene_name_refuses_a_bad_one_in_one_line(name: str, tmp_path: Path, capsys,
                                                                              nusc_sample_dir: Path) -> None:
    from cm3d_pipeline.commands import cli

    from tests.tiny_logs import write_tiny_log

    log = write_tiny_log(tmp_path / "logs" / "ok.mcap", scene="ok")
    commands = [
        ["import", "nusc-sample", str(nusc_sample_dir), "--out", str(tmp_path / "logs"), "--scene-name", name],
        ["label", "--logs", str(tmp_path / "logs"), "--labels", str(tmp_path / "labels"), "--scenes", name],
        ["export", "--format", "nuscenes", "--labels", str(tmp_path / "labels"), "--out", str(tmp_path / "out"), "--scenes", name],
    ]
    for args in commands:
        code = cli.main(args)
        err = capsys.readouterr().err.strip()
        assert code == 2 and len(err.splitlines()) == 1 and "error" in err, (args[0], err)
    assert [p for p in tmp_path.rglob("*") if p.is_file()] == [log]  # nothing written, anywhere


def test_cli_commands_refuse_bad_scene_names_in_one_line(tmp_path: Path, capsys) -> None:
    from cm3d_pipeline.commands import cli

    store = LabelStore(tmp_path / "labels")
    store.write("scene_manifest", {"scene": "ok"}, scene="ok")
    code = cli.main(["export", "--format", "nuscenes", "--labels", str(tmp_path / "labels"), "--out", str(tmp_path / "out"),
                     "--scenes", "../../etc"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "'../../etc'" in err
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
