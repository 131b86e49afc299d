"""The one labeling settings object every 3D stage reads, so a run cannot mix settings.

`LabelingSettings` holds dotted overrides of `cm3d_pipeline.labeling.config.LabelingConfig`
(e.g. '{"lift.compensate_medoid": false}'); the stages, the relabel schedule (which compares
stored labels with the current settings) and the ablation rows all read it here.
"""

import json

import dagster as dg
from pydantic import PrivateAttr

from cm3d_pipeline.labeling.config import LabelingConfig


class LabelingSettings(dg.ConfigurableResource):
    """Settings of the 3D labeling stages.

    Attributes:
        overrides_json: dotted LabelingConfig overrides as a JSON object ("{}" = METHOD.md's defaults).
    """

    overrides_json: str = "{}"
    _config: LabelingConfig | None = PrivateAttr(default=None)

    def setup_for_execution(self, context: dg.InitResourceContext) -> None:
        self._config = self.build()

    def build(self) -> LabelingConfig:
        """The defaults with the overrides (raises LabelingConfigError naming a bad field)."""
        return LabelingConfig().with_overrides(**json.loads(self.overrides_json or "{}"))

    def config(self) -> LabelingConfig:
        """The run's config (built once per run)."""
        if self._config is None:
            self._config = self.build()
        return self._config

    @classmethod
    def from_overrides(cls, overrides: dict | None) -> "LabelingSettings":
        return cls(overrides_json=json.dumps(overrides or {}, sort_keys=True))
