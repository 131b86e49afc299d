"""Dagster resources of cm3d: the sensor-log store and the label-store IO manager."""

from resources.label_store import LabelStoreIOManager
from resources.sensor_logs import SensorLogStore

__all__ = ["LabelStoreIOManager", "SensorLogStore"]
