"""The typed resource settings: LabelingSettings and DetectorTraining take nested, typed overrides
(Dagster config classes mirroring the config dataclasses), build exactly the configs the codec
builds, and refuse bad fields by name, from Python and from a launch's run config."""

from __future__ import annotations

import dataclasses
from typing import Literal, Optional

import dagster as dg
import pytest

from cm3d_pipeline.config_codec import to_plain
from cm3d_pipeline.labeling.config import LabelingConfig, LabelingConfigError, ablation_configs
from cm3d_pipeline.training.camera_config import load_camera_preset
from cm3d_pipeline.training.config import TrainingConfig, TrainingConfigError, preset_names
from resources.config_schema import dotted, overrides_class
from resources.labeling import LabelingOverrides, LabelingSettings
from resources.training import DetectorTraining


def _changed(config: object, base: object, prefix: str = "") -> dict:
    """The dotted fields where `config` differs from `base` (field level, dicts whole)."""
    out = {}
    for f in dataclasses.fields(config):
        a, b = getattr(config, f.name), getattr(base, f.name)
        if dataclasses.is_dataclass(a):
            out.update(_changed(a, b, f"{prefix}{f.name}."))
        elif a != b:
            out[f"{prefix}{f.name}"] = to_plain(a)
    return out


def test_every_ablation_row_and_training_preset_builds_the_same_config_through_the_typed_settings() -> None:
    for name, config in ablation_configs().items():
        settings = LabelingSettings.from_overrides(_changed(config, LabelingConfig()))
        assert settings.build() == config, name
    for preset in preset_names():
        overrides = {"optim.batch_size": 3, "data.task_groups": [["car"], ["pedestrian", "bicycle"]]}
        training = DetectorTraining.from_overrides(preset, overrides)
        assert training.base_config() == TrainingConfig.preset_config(preset).with_overrides(**overrides), preset


def test_the_camera_models_read_the_camera_preset_and_image_backbone_weights() -> None:
    training = DetectorTraining.from_overrides("tiny", camera_preset="nuscenes", image_backbone_weights="/weights/resnet18.pt")
    assert training.camera("bevfusion") == load_camera_preset("nuscenes").with_overrides(backbone_weights="/weights/resnet18.pt")
    assert training.camera("centerpoint") is None
    assert DetectorTraining.from_overrides("tiny").camera("bevfusion-c") == load_camera_preset("tiny")


def test_a_path_into_a_dict_field_keeps_its_other_entries() -> None:
    settings = LabelingSettings.from_overrides({"motion.max_speed_mps.car": 5.0})
    speeds = settings.build().motion.max_speed_mps
    assert speeds["car"] == 5.0 and speeds["pedestrian"] == LabelingConfig().motion.max_speed_mps["pedestrian"]
    assert settings.dotted_overrides() == {"motion.max_speed_mps": speeds}


@pytest.mark.parametrize("overrides, field", [({"nms.bogus": 1}, "nms.bogus"), ({"lift.shape_priors": "mean"}, "lift.shape_priors"),
                                              ({"lift.min_points": -1}, "min_points")])
def test_bad_overrides_fail_naming_the_field(overrides: dict, field: str) -> None:
    with pytest.raises(LabelingConfigError, match=field.replace(".", r"\.")):
        LabelingSettings.from_overrides(overrides)


def test_a_bad_training_preset_or_field_fails_naming_it() -> None:
    with pytest.raises(TrainingConfigError, match="unknown preset"):
        DetectorTraining.from_overrides("nope")
    with pytest.raises(TrainingConfigError, match=r"optim\.batch_sizes"):
        DetectorTraining.from_overrides("tiny", {"optim.batch_sizes": 2})


@dg.asset
def _settings_seen(labeling: LabelingSettings, detector_training: DetectorTraining) -> dict:
    config, training = labeling.config(), detector_training.base_config()
    return {"nms": config.nms.enabled, "priors": config.lift.shape_priors, "speeds": config.motion.max_speed_mps,
            "batch": training.optim.batch_size, "groups": training.data.task_groups}


def _launch(run_config: dict) -> dg.ExecuteInProcessResult:
    resources = {"labeling": LabelingSettings.configure_at_launch(), "detector_training": DetectorTraining.configure_at_launch()}
    return dg.materialize([_settings_seen], resources=resources, run_config={"resources": run_config})


def test_a_launch_sets_the_typed_fields_by_name() -> None:
    """What the launchpad or `dagster asset materialize --config` sends: nested fields, no JSON strings."""
    result = _launch({"labeling": {"config": {"overrides": {"nms": {"enabled": False}, "lift": {"shape_priors": "dataset_mean"},
                                                           "motion": {"max_speed_mps": {"car": 7.0}}}}},
                      "detector_training": {"config": {"preset": "tiny", "overrides": {"optim": {"batch_size": 2},
                                                                                     "data": {"task_groups": [["car"], ["bus"]]}}}}})
    seen = result.output_for_node("_settings_seen")
    assert seen == {"nms": False, "priors": "dataset_mean", "speeds": {"car": 7.0}, "batch": 2, "groups": (("car",), ("bus",))}


def test_a_launch_with_an_unknown_or_mistyped_field_is_refused_before_it_runs() -> None:
    with pytest.raises(dg.DagsterInvalidConfigError, match="bogus"):
        _launch({"labeling": {"config": {"overrides": {"nms": {"bogus": True}}}}, "detector_training": {"config": {}}})
    with pytest.raises(dg.DagsterInvalidConfigError, match="batch_size"):
        _launch({"labeling": {"config": {}}, "detector_training": {"config": {"overrides": {"optim": {"batch_size": "two"}}}}})
    with pytest.raises(dg.DagsterResourceFunctionError) as failed:  # a string field whose choices the config checks
        _launch({"labeling": {"config": {"overrides": {"lift": {"shape_priors": "mean"}}}}, "detector_training": {"config": {}}})
    assert isinstance(failed.value.__cause__, LabelingConfigError) and "lift.shape_priors='mean'" in str(failed.value.__cause__)


def test_the_typed_fields_carry_the_config_docstrings_and_choices() -> None:
    lift = LabelingOverrides.model_fields["lift"].default_factory
    fields = lift.model_fields
    assert "in front of a camera" in fields["min_depth_m"].description
    assert "'llm', 'dataset_mean'" in fields["shape_priors"].description
    assert "(3x3, once)" in fields["erosion_iterations"].description  # "erosion_kernel_px, erosion_iterations: ..."
    assert all(f.default is None for f in fields.values())


def test_a_field_the_overrides_cannot_express_is_refused_when_the_class_is_built() -> None:
    @dataclasses.dataclass(frozen=True)
    class WithOptional:
        radius: Optional[float] = None

    @dataclasses.dataclass(frozen=True)
    class Mixed:
        pair: tuple[int, str] = (1, "a")

    with pytest.raises(TypeError, match=r"WithOptional\.radius"):
        overrides_class(WithOptional)
    with pytest.raises(TypeError, match=r"Mixed\.pair"):
        overrides_class(Mixed)

    @dataclasses.dataclass(frozen=True)
    class Fine:
        mode: Literal["a", "b"] = "a"
        sizes: tuple[float, float] = (1.0, 2.0)

    Overrides = overrides_class(Fine)
    assert dotted(Overrides(mode="b")) == {"mode": "b"}
