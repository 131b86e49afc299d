"""IO manager over the label store: one file per (asset, scene, frame), multi-partition runs.

Partitioned assets exchange dicts keyed by partition key string (`"007|scene-0001"` for frame
assets, `"scene-0001"` for scene assets): an asset run over many partitions returns one dict
and the IO manager writes each entry to its own file; a load returns a dict of the upstream
partitions this step needs. Loads log one summary line, never an event per partition.
Frames that a scene does not have are absent from the store and from loaded dicts.
"""


from typing import Any

import dagster as dg

from cm3d_pipeline import paths
from cm3d_pipeline.errors import Cm3dError
from cm3d_pipeline.labelstore import LabelStore


def split_partition_key(partition_key: str | dg.MultiPartitionKey) -> tuple[str, str | None]:
    """(scene, frame) of a frame key `"007|scene"`, or (scene, None) of a scene key."""
    if isinstance(partition_key, dg.MultiPartitionKey):
        dims = partition_key.keys_by_dimension
        return dims["scene"], dims["frame"]
    if "|" in partition_key:
        frame, scene = partition_key.split("|", 1)
        return scene, frame
    return partition_key, None


class LabelStoreRoot(dg.ConfigurableResource):
    """The label store's root (default $CM3D_HOME/labels): its one owner. The IO manager holds this
    resource, and the stages that read many frames directly take it as `label_store`."""

    root: str = ""

    @property
    def path(self) -> str:
        return str(paths.label_dir(self.root or None))

    @property
    def store(self) -> LabelStore:
        return LabelStore(self.path)


class LabelStoreIOManager(dg.ConfigurableIOManager):
    """Stores asset values in the label store of `label_store` (the same LabelStoreRoot resource the
    stages take, so one run cannot read and write two roots)."""

    label_store: LabelStoreRoot

    @property
    def store(self) -> LabelStore:
        return self.label_store.store

    def _asset_name(self, context: dg.InputContext | dg.OutputContext) -> str:
        return "/".join(context.asset_key.path)

    def handle_output(self, context: dg.OutputContext, obj: Any) -> None:
        asset, store = self._asset_name(context), self.store
        if not context.has_asset_partitions:
            path = store.write(asset, obj)
            context.add_output_metadata({"path": dg.MetadataValue.path(str(path))})
            return
        if not isinstance(obj, dict):
            raise Cm3dError(f"asset {asset}: a partitioned asset must return a dict keyed by partition key, got {type(obj).__name__}")
        requested = set(context.asset_partition_keys)
        unknown = sorted(set(obj) - requested)
        if unknown:
            raise Cm3dError(f"asset {asset}: returned values for partitions this run does not cover: {unknown[:5]}")
        for key, value in obj.items():
            scene, frame = split_partition_key(key)
            store.write(asset, value, scene=scene, frame=frame)
        skipped = len(requested) - len(obj)
        context.add_output_metadata({"partitions_written": len(obj), "partitions_skipped": skipped})
        if skipped:
            context.log.info(f"{asset}: {skipped} partitions have no value (frames their scene does not have); nothing stored for them")

    def load_input(self, context: dg.InputContext) -> Any:
        asset, store = self._asset_name(context), self.store
        if not context.has_asset_partitions:
            return store.read(asset)
        values: dict[str, Any] = {}
        missing = 0
        for key in context.asset_partition_keys:
            scene, frame = split_partition_key(key)
            if store.find(asset, scene, frame) is None:
                missing += 1
                continue
            values[str(key)] = store.read(asset, scene, frame)
        if missing:
            context.log.debug(f"{asset}: {missing} of {len(context.asset_partition_keys)} upstream partitions have nothing stored")
        return values
