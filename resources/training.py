"""Resources of the training stages: how detectors are trained, and where the label store is.

`DetectorTraining` is the one place for the settings every model stage shares (preset, config
overrides, device, processes): the pre-trained model and the models initialised from it must
share an architecture, so they read it here, not from per-stage run config. It builds and
checks its config when a run starts, so a bad preset or field fails before any training.
"""

from typing import Any

import dagster as dg
from pydantic import PrivateAttr

from cm3d_pipeline.training.camera_config import (
    CAMERA_MODELS, MODEL_KINDS, CameraConfig, default_camera_preset, load_camera_preset,
)
from cm3d_pipeline.training.config import TrainingConfig, TrainingConfigError
from resources.config_schema import dotted, from_dotted, overrides_class

TrainingOverrides = overrides_class(TrainingConfig)


class DetectorTraining(dg.ConfigurableResource):
    """Detector settings shared by every model stage.

    Attributes:
        preset: training preset ("nuscenes" for real drives on a GPU, "tiny" for CPU and tests).
        overrides: TrainingConfig fields to change on top of the preset, nested as the config is
            (e.g. optim.batch_size, data.num_sweeps); empty fields keep the preset's values.
        device: "cpu" or "cuda".
        nproc: processes per model run; > 1 trains under torchrun (one per GPU; camera models train in one).
        camera_preset: camera branch preset of the camera models (bevfusion, bevfusion-c); empty: "tiny"
            with the tiny preset, else "nuscenes" (as `cm3d train`). Which model a stage trains is its
            asset's (`build_training_graph(model=...)`), not a setting here.
        image_backbone_weights: a local state_dict file the camera models' image backbone starts
            from (`camera.backbone_weights`, as `cm3d train --image-backbone-weights`); empty: random.
    """

    preset: str = "nuscenes"
    overrides: TrainingOverrides = TrainingOverrides()  # type: ignore[valid-type]
    device: str = "cpu"
    nproc: int = 1
    camera_preset: str = ""
    image_backbone_weights: str = ""
    _config: TrainingConfig | None = PrivateAttr(default=None)

    def setup_for_execution(self, context: dg.InitResourceContext) -> None:
        self._config = self.base_config()
        if self.camera_preset:
            load_camera_preset(self.camera_preset)  # a bad name fails before any training

    def base_config(self) -> TrainingConfig:
        """The preset with the overrides (raises TrainingConfigError naming a bad field)."""
        return TrainingConfig.preset_config(self.preset).with_overrides(**dotted(self.overrides))

    def config(self, **stage: object) -> TrainingConfig:
        """The shared config with one stage's dotted overrides (None values keep the shared ones)."""
        base = self._config if self._config is not None else self.base_config()
        return base.with_overrides(**{k: v for k, v in stage.items() if v is not None})

    def camera(self, model: str) -> CameraConfig | None:
        """The camera config of a `model` kind: None for CenterPoint (raises TrainingConfigError for an unknown kind or preset)."""
        if model not in MODEL_KINDS:
            raise TrainingConfigError("model", model, f"unknown model kind; available: {', '.join(MODEL_KINDS)}")
        if model not in CAMERA_MODELS:
            return None
        name = self.camera_preset or default_camera_preset(self.preset)
        return load_camera_preset(name).with_overrides(backbone_weights=self.image_backbone_weights)

    @classmethod
    def from_overrides(cls, preset: str = "nuscenes", overrides: dict[str, Any] | None = None, **fields: Any) -> "DetectorTraining":
        """The settings of a preset and dotted overrides (raises TrainingConfigError naming a bad preset or field)."""
        typed = from_dotted(TrainingOverrides, TrainingConfig.preset_config(preset), overrides or {})
        return cls(preset=preset, overrides=typed, **fields)
