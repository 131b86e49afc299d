"""Resources of the training stages: how detectors are trained, and where the label store is.

`DetectorTraining` is the one place for the settings every model stage shares (preset, config
overrides, device, processes): the pre-trained model and the models initialised from it must
share an architecture, so they read it here, not from per-stage run config. It builds and
checks its config when a run starts, so a bad preset or field fails before any training.
"""

import json

import dagster as dg
from pydantic import PrivateAttr

from cm3d_pipeline.training.config import TrainingConfig


class DetectorTraining(dg.ConfigurableResource):
    """Detector settings shared by every model stage.

    Attributes:
        preset: training preset ("nuscenes" for real drives on a GPU, "tiny" for CPU and tests).
        overrides_json: dotted TrainingConfig overrides as a JSON object, e.g.
            '{"optim.batch_size": 8, "data.num_sweeps": 5}'.
        device: "cpu" or "cuda".
        nproc: processes per model run; > 1 trains under torchrun (one per GPU).
    """

    preset: str = "nuscenes"
    overrides_json: str = "{}"
    device: str = "cpu"
    nproc: int = 1
    _config: TrainingConfig | None = PrivateAttr(default=None)

    def setup_for_execution(self, context: dg.InitResourceContext) -> None:
        self._config = self.base_config()

    def base_config(self) -> TrainingConfig:
        """The preset with the overrides (raises TrainingConfigError naming a bad field)."""
        return TrainingConfig.preset_config(self.preset).with_overrides(**json.loads(self.overrides_json or "{}"))

    def config(self, **stage: object) -> TrainingConfig:
        """The shared config with one stage's dotted overrides (None values keep the shared ones)."""
        base = self._config if self._config is not None else self.base_config()
        return base.with_overrides(**{k: v for k, v in stage.items() if v is not None})
