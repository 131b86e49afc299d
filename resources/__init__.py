"""Dagster resources of cm3d: the sensor-log store, the label store (IO manager and root), training settings."""

from resources.label_store import LabelStoreIOManager, LabelStoreRoot
from resources.sensor_logs import SensorLogStore
from resources.training import DetectorTraining

__all__ = ["DetectorTraining", "LabelStoreIOManager", "LabelStoreRoot", "SensorLogStore"]
