"""The one labeling settings object every 3D stage reads, so a run cannot mix settings.

`LabelingSettings.overrides` is a typed, nested mirror of
`cm3d_pipeline.labeling.config.LabelingConfig` (resources/config_schema.py): every field left
empty keeps METHOD.md's value, so the launchpad shows each setting by name and type. The stages,
the relabel schedule (which compares stored labels with the current settings) and the ablation
rows all read the built config here.
"""

from typing import Any

import dagster as dg
from pydantic import PrivateAttr

from cm3d_pipeline.labeling.config import LabelingConfig
from resources.config_schema import dotted, from_dotted, overrides_class

LabelingOverrides = overrides_class(LabelingConfig)


class LabelingSettings(dg.ConfigurableResource):
    """Settings of the 3D labeling stages.

    Attributes:
        overrides: LabelingConfig fields to change, nested as the config is (e.g. nms.enabled);
            empty = METHOD.md's defaults.
    """

    overrides: LabelingOverrides = LabelingOverrides()  # type: ignore[valid-type]
    _config: LabelingConfig | None = PrivateAttr(default=None)

    def setup_for_execution(self, context: dg.InitResourceContext) -> None:
        self._config = self.build()

    def build(self) -> LabelingConfig:
        """The defaults with the overrides (raises LabelingConfigError naming a bad field)."""
        return LabelingConfig().with_overrides(**self.dotted_overrides())

    def config(self) -> LabelingConfig:
        """The run's config (built once per run)."""
        if self._config is None:
            self._config = self.build()
        return self._config

    def dotted_overrides(self) -> dict[str, Any]:
        """The overrides as dotted fields, e.g. {"nms.enabled": False}."""
        return dotted(self.overrides)

    @classmethod
    def from_overrides(cls, overrides: dict[str, Any] | None) -> "LabelingSettings":
        """The settings of dotted overrides (raises LabelingConfigError naming a bad field)."""
        return cls(overrides=from_dotted(LabelingOverrides, LabelingConfig(), overrides or {}))
