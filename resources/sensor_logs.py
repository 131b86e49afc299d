"""The sensor-log store resource: where scenes' MCAP logs live and how to open them."""


import dagster as dg

from cm3d_pipeline import paths
from cm3d_pipeline.errors import PartitionError
from cm3d_pipeline.scenes import LogFile, discover_logs
from cm3d_pipeline.sensors.reader import SceneLog
from cm3d_pipeline.storage import StoragePath


class SensorLogStore(dg.ConfigurableResource):
    """A folder or URL prefix (s3://bucket/logs) of `<scene>.mcap` logs (default: $CM3D_HOME/logs, else ~/.cm3d/logs)."""

    log_dir: str = ""

    @property
    def directory(self) -> StoragePath:
        return paths.log_dir(self.log_dir or None)

    def discover(self, skipped: list[LogFile] | None = None) -> dict[str, LogFile]:
        """All logs in the directory, by scene name; files with invalid names go to `skipped` (scenes.discover_logs)."""
        return discover_logs(self.directory, skipped)

    def path(self, scene: str) -> StoragePath:
        """The log file of a scene (raises PartitionError when there is none)."""
        path = self.directory / f"{scene}.mcap"
        if not path.is_file():
            raise PartitionError(scene, f"no sensor log {path}; the scene may have been removed from {self.directory}")
        return path

    def open(self, scene: str) -> SceneLog:
        """Open a scene's log for random access by keyframe."""
        return SceneLog(self.path(scene))
