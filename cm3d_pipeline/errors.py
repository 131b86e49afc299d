"""One error family for the project: every message names the file, topic, frame or field at fault."""

from __future__ import annotations

from pathlib import Path


class Cm3dError(Exception):
    """Base class of every error cm3d raises on bad input or configuration."""


class SensorLogError(Cm3dError):
    """A sensor log (MCAP file) is missing, truncated, corrupt or violates the format spec."""

    def __init__(
        self,
        path: str | Path,
        problem: str,
        *,
        topic: str | None = None,
        timestamp_ns: int | None = None,
    ) -> None:
        self.path = str(path)
        self.problem = problem
        self.topic = topic
        self.timestamp_ns = timestamp_ns
        where = [f"file {self.path}"]
        if topic is not None:
            where.append(f"topic {topic}")
        if timestamp_ns is not None:
            where.append(f"timestamp {timestamp_ns} ns")
        super().__init__(f"{', '.join(where)}: {problem}")


class IncompleteLogError(SensorLogError):
    """A sensor log ends early (too short, no end magic, no summary): truncated, or still being copied."""


class DatasetError(Cm3dError):
    """A dataset directory given to an importer is incomplete or malformed."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = str(path)
        super().__init__(f"{self.path}: {problem}")


class PartitionError(Cm3dError):
    """A partition key names a scene or frame that does not exist."""

    def __init__(self, partition_key: str, problem: str) -> None:
        self.partition_key = partition_key
        super().__init__(f"partition {partition_key!r}: {problem}")


class ConfigValueError(Cm3dError):
    """A configuration value is out of range; the message names the config, the field and the value.

    Subclasses set `config_name`, the prefix that says which configuration is at fault.
    """

    config_name = "config"

    def __init__(self, field_name: str, value: object, problem: str) -> None:
        self.field_name = field_name
        self.value = value
        super().__init__(f"{self.config_name} {field_name}={value!r}: {problem}")

    @classmethod
    def require(cls, ok: bool, field_name: str, value: object, problem: str) -> None:
        """Raise this error for `field_name` unless `ok`."""
        if not ok:
            raise cls(field_name, value, problem)


class MissingExtraError(Cm3dError):
    """An optional dependency is not installed; the message says which pip install fixes it."""

    def __init__(self, module: str, extra: str, purpose: str) -> None:
        super().__init__(
            f"{purpose} needs the Python package {module!r}, which is not installed; "
            f"run: pip install 'cm3d[{extra}]'"
        )
