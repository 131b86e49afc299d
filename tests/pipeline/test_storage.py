"""Locations as local paths or fsspec URLs (cm3d_pipeline.storage), without a server: fsspec's
in-memory filesystem takes the remote code path (whole-object uploads, one-call listings)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from cm3d_pipeline import paths
from cm3d_pipeline.labelstore import LabelStore
from cm3d_pipeline.scenes import discover_logs
from cm3d_pipeline.storage import StorageError, as_path, is_remote, is_url


def test_local_paths_stay_pathlib_and_urls_become_remote_paths(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HOME", "/home/someone")
    assert as_path("~/labels") == Path("/home/someone/labels") and not is_remote(as_path("~/labels"))
    assert as_path("file:///data/labels") == Path("/data/labels")
    remote = as_path("memory://cm3d/labels")
    assert is_url("memory://cm3d/labels") and is_remote(remote) and str(remote / "a" / "b.json") == "memory://cm3d/labels/a/b.json"
    with pytest.raises(StorageError, match="nosuch://bucket/x: cannot open this storage URL"):
        as_path("nosuch://bucket/x")


def test_the_label_store_round_trips_every_value_type_on_a_remote_filesystem() -> None:
    store = LabelStore("memory://cm3d-store/labels")
    table = pa.table({"x": [1.0, 2.0]})
    store.write("frame_cuboids", table, scene="s1", frame="000")
    store.write("frame_cuboids", table, scene="s1", frame="001")
    store.write("lidar_sweeps", np.arange(10, dtype=np.float32).reshape(2, 5), scene="s1", frame="000")
    store.write("scene_manifest", {"scene": "s1"}, scene="s1")
    store.write("pseudo_label_eval_all", {"mAP": 0.5})
    assert store.read("frame_cuboids", "s1", "001").equals(table)
    assert store.read("lidar_sweeps", "s1", "000").shape == (2, 5)
    assert store.read("scene_manifest", "s1") == {"scene": "s1"} and store.read("pseudo_label_eval_all") == {"mAP": 0.5}
    assert store.frames("frame_cuboids", "s1") == ["000", "001"] and store.scenes("frame_cuboids") == ["s1"]
    assert store.assets() == ["frame_cuboids", "lidar_sweeps", "pseudo_label_eval_all", "scene_manifest"]
    # A value of another type replaces the old file, which is removed.
    store.write("frame_cuboids", {"replaced": True}, scene="s1", frame="000")
    assert store.read("frame_cuboids", "s1", "000") == {"replaced": True}
    assert str(store.find("frame_cuboids", "s1", "000")).endswith("000.json")
    assert store.root.fs.find(store.root.path + "/frame_cuboids/s1") == ["/cm3d-store/labels/frame_cuboids/s1/000.json",
                                                                        "/cm3d-store/labels/frame_cuboids/s1/001.parquet"]


def test_discovery_on_a_remote_prefix_refuses_a_missing_one_and_finds_logs(tmp_path: Path) -> None:
    from cm3d_pipeline.errors import Cm3dError

    with pytest.raises(Cm3dError, match="memory://cm3d-nothing/logs does not exist"):
        discover_logs("memory://cm3d-nothing/logs")
    logs = as_path("memory://cm3d-logs/logs")
    (logs / "scene-a.mcap").write_bytes(b"x" * 10)
    (logs / ".scene-b.mcap.partial").write_bytes(b"x")
    (logs / "notes.txt").write_bytes(b"x")
    found = discover_logs("memory://cm3d-logs/logs")
    assert list(found) == ["scene-a"] and found["scene-a"].size == 10


def test_the_code_location_folders_come_from_the_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("CM3D_HOME", str(tmp_path))
    for env in ("CM3D_LOGS", "CM3D_LABELS", "CM3D_EXPORTS"):
        monkeypatch.delenv(env, raising=False)
    assert (paths.log_dir(), paths.label_dir(), paths.export_dir()) == (tmp_path / "logs", tmp_path / "labels", tmp_path / "exports")
    monkeypatch.setenv("CM3D_LABELS", "s3://drives/labels")
    monkeypatch.setenv("CM3D_LOGS", str(tmp_path / "elsewhere"))
    assert str(paths.label_dir()) == "s3://drives/labels" and paths.log_dir() == tmp_path / "elsewhere"
    assert paths.label_dir(tmp_path / "given") == tmp_path / "given"  # an explicit location wins
