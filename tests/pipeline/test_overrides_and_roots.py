"""`--set` reads one syntax for every command; `cm3d label` keeps one label root per instance."""

from __future__ import annotations

from pathlib import Path

import dagster as dg
import pytest

from cm3d_pipeline.commands.overrides import parse_overrides
from cm3d_pipeline.errors import Cm3dError
from cm3d_pipeline.orchestration.roots import choose_roots, location_label_root
from resources.settings_file import load_resource_settings, recorded_paths


def test_set_takes_field_equals_json_and_json_objects_later_ones_winning() -> None:
    items = ["nms.enabled=false", "grid.pillar_size_m=[0.25, 0.25]", "lift.shape_priors=dataset_mean",
             '{"fusion.enabled": false, "nms.enabled": true}']
    assert parse_overrides(items) == {"nms.enabled": True, "grid.pillar_size_m": [0.25, 0.25],
                                      "lift.shape_priors": "dataset_mean", "fusion.enabled": False}
    for bad, words in [("nms.enabled", "expected FIELD=JSON"), ("=3", "expected FIELD=JSON"), ("{nope", "is not a JSON object"),
                       ("[1, 2]", "expected FIELD=JSON")]:
        with pytest.raises(Cm3dError, match=words):
            parse_overrides([bad])


def test_the_label_root_is_recorded_once_and_a_second_one_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                  capsys: pytest.CaptureFixture) -> None:
    monkeypatch.setenv("CM3D_HOME", str(tmp_path / "home"))
    monkeypatch.delenv("CM3D_LABELS", raising=False)
    monkeypatch.delenv("CM3D_LOGS", raising=False)
    logs, mine, other = tmp_path / "logs", tmp_path / "mine", tmp_path / "other"
    with dg.instance_for_test() as instance:
        assert choose_roots(instance, logs, str(mine)) == mine  # a fresh instance: recorded for the code location
        assert recorded_paths() == {"logs": str(logs), "labels": str(mine)} and location_label_root() == mine
        assert load_resource_settings() == {"log_dir": str(logs), "label_root": str(mine)}
        assert "now reads labels from" in capsys.readouterr().out
        assert choose_roots(instance, logs, None) == mine  # no --labels: the recorded root
        instance.report_runless_asset_event(dg.AssetMaterialization("scene_manifest", partition="scene-a"))
        with pytest.raises(Cm3dError) as refused:
            choose_roots(instance, logs, str(other))
        assert str(mine) in str(refused.value) and str(other) in str(refused.value) and "DAGSTER_HOME" in str(refused.value)
        monkeypatch.setenv("CM3D_LABELS", str(other))  # the variable wins over the file, and names itself when refusing
        assert load_resource_settings() == {"log_dir": str(logs)}
        with pytest.raises(Cm3dError, match=r"\$CM3D_LABELS"):
            choose_roots(instance, logs, str(mine))


def test_a_bad_paths_section_names_the_file_and_the_key(tmp_path: Path) -> None:
    (tmp_path / "resources.json").write_text('{"paths": {"labelz": "/x"}}')
    with pytest.raises(Cm3dError, match=r"resources.json: paths.labelz is not a path of the file; paths: logs, labels"):
        load_resource_settings(tmp_path)
    (tmp_path / "resources.json").write_text('["not", "an", "object"]')
    with pytest.raises(Cm3dError, match="expected a JSON object"):
        load_resource_settings(tmp_path)
