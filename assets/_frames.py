"""Helpers shared by per-frame assets: which requested frames exist, their keys, and frames that fail alone."""

import weakref
from collections import defaultdict
from collections.abc import Callable, Mapping
from typing import Any

import dagster as dg
import pyarrow as pa

from cm3d_pipeline.boxes import empty_boxes
from cm3d_pipeline.errors import Cm3dError, PartitionError
from cm3d_pipeline.failures import FrameFailure, split_failures
from cm3d_pipeline.labeling.detectors.errors import FRAME_DATA_ERRORS
from cm3d_pipeline.scenes import frame_index
from resources.label_store import split_partition_key

# A per-frame input: partition key -> the upstream value, or its FrameFailure (typed Any for Dagster's check).
FrameInputs = dict[str, Any]

# The run's partition keys per step context: Dagster resolves the run's key range against the
# instance's dynamic partitions on every `partition_keys` read (a few queries; ~27 ms on SQLite).
_RUN_KEYS: "weakref.WeakKeyDictionary[dg.AssetExecutionContext, dict[str, None]]" = weakref.WeakKeyDictionary()


def run_partition_keys(context: dg.AssetExecutionContext) -> dict[str, None]:
    """The partition keys this run targets, in Dagster's order (a dict, for quick membership), resolved once per step."""
    keys = _RUN_KEYS.get(context)
    if keys is None:
        keys = _RUN_KEYS[context] = dict.fromkeys(str(k) for k in context.partition_keys)
    return keys


def add_frame_metadata(context: dg.AssetExecutionContext, key: str, metadata: Mapping[str, Any]) -> None:
    """`context.add_asset_metadata(metadata, partition_key=key)` without re-resolving the run's range per call.

    Dagster's public call checks `key` against the run's partition range by re-resolving that
    range on the instance each time (28 ms per call on SQLite, two calls per frame in the 2D
    stages: bench/results/pipeline.json). This checks against the keys resolved once per step and
    hands the metadata to the step's accumulator, as the public call does after its check; a
    Dagster without that accumulator gets the public call.

    Raises:
        PartitionError: `key` is not one of the run's partitions.
    """
    if key not in run_partition_keys(context):
        raise PartitionError(key, "metadata for a partition this run does not target")
    step = getattr(context.op_execution_context, "_step_execution_context", None)
    accumulator = getattr(step, "_metadata_accumulator", None)
    if accumulator is None or not hasattr(accumulator, "with_additional_asset_metadata"):
        context.add_asset_metadata(metadata, partition_key=key)
        return
    step._metadata_accumulator = accumulator.with_additional_asset_metadata(  # type: ignore[union-attr]
        asset_key=context.assets_def.key, partition_key=key, metadata=metadata)


def frames_by_scene(context: dg.AssetExecutionContext, manifests: dict[str, dict]) -> dict[str, list[tuple[str, int]]]:
    """Requested partitions grouped by scene as (partition key, keyframe index), existing frames only.

    Args:
        manifests: scene_manifest values keyed by scene.

    Raises:
        PartitionError: a single requested partition names a frame its scene does not have, or
            a scene has no manifest.
    """
    keys = list(run_partition_keys(context))
    grouped: dict[str, list[tuple[str, int]]] = defaultdict(list)
    skipped = []
    for key in keys:
        scene, frame = split_partition_key(key)
        if scene not in manifests:
            raise PartitionError(key, f"scene {scene} has no scene_manifest; materialize scene_manifest first")
        index = frame_index(frame or "")
        if index >= manifests[scene]["num_keyframes"]:
            skipped.append(key)
            continue
        grouped[scene].append((str(key), index))
    if skipped and len(keys) == 1:
        scene, _ = split_partition_key(keys[0])
        raise PartitionError(keys[0], f"scene {scene} has only {manifests[scene]['num_keyframes']} keyframes")
    if skipped:
        context.log.warning(f"skipping {len(skipped)} partitions that name frames their scene does not have: {skipped[:5]}")
    return dict(grouped)

def check_all_frames(asset: str, scene: str, manifest: dict, values: dict[str, object]) -> None:
    """Raise when a scene-level fan-in misses any of the scene's frames."""
    have = {split_partition_key(k)[1] for k in values}
    missing = [f for f in manifest["frames"] if f not in have]
    if missing:
        raise PartitionError(scene, f"{asset} is not materialized for frames {missing[:10]}{' ...' if len(missing) > 10 else ''}")


def scene_boxes(asset: str, scene: str, manifest: dict, values: FrameInputs) -> pa.Table:
    """One scene's per-frame box tables (a fan-in dict of many scenes) concatenated in frame order;
    frames that failed alone (FrameFailure) add no boxes (scene_failures lists them).

    Raises:
        PartitionError: a frame the scene has is missing (check_all_frames).
    """
    mine = {k: t for k, t in values.items() if split_partition_key(k)[0] == scene}
    check_all_frames(asset, scene, manifest, mine)
    tables = [mine[k] for k in sorted(mine) if not isinstance(mine[k], FrameFailure)]
    return pa.concat_tables(tables) if tables else empty_boxes()


def scene_failures(scene: str, values: dict[str, Any]) -> dict[str, FrameFailure]:
    """{frame key "007": failure} of one scene's frames in a fan-in dict (frames that failed alone)."""
    return {str(split_partition_key(k)[1]): v for k, v in values.items()
            if isinstance(v, FrameFailure) and split_partition_key(k)[0] == scene}


class FrameValues:
    """The values one per-frame stage run returns: each frame's value, or its FrameFailure.

    A frame whose own data is damaged (FRAME_DATA_ERRORS) or whose upstream value is a failure
    gets a FrameFailure (logged, and in the partition's metadata: stage, error, file, topic,
    time) and the run goes on; `result` raises only when no requested frame landed. A stage
    stores each frame's value in `values` itself (`attempt` only runs it).
    """

    def __init__(self, context: dg.AssetExecutionContext, stage: str) -> None:
        self.context, self.stage = context, stage
        self.values: dict[str, Any] = {}

    def attempt(self, key: str, fn: Callable[[], Any], *upstream: Any) -> Any | None:
        """fn()'s result for frame `key`; None when an upstream value is a failure or fn raises on
        damaged data (the frame's failure is then recorded)."""
        failure = next((u for u in upstream if isinstance(u, FrameFailure)), None)
        if failure is not None:
            self.fail(key, failure)
            return None
        try:
            return fn()
        except FRAME_DATA_ERRORS as exc:
            self.fail(key, exc)
            return None

    def fail(self, key: str, cause: Cm3dError | FrameFailure) -> None:
        """Record that frame `key` failed: here (an error) or upstream (a failure passed on)."""
        failure = cause if isinstance(cause, FrameFailure) else FrameFailure.of(self.stage, cause)
        self.values[key] = failure
        where = "" if failure.stage == self.stage else f" (upstream: {failure.stage})"
        self.context.log.error(f"{self.stage}: keyframe {key} failed alone{where}: {failure.error}")
        add_frame_metadata(self.context, key, {
            "failed": True, "failed_stage": failure.stage, "error": failure.error, "file": failure.file,
            "topic": failure.topic, "timestamp_ns": -1 if failure.timestamp_ns is None else failure.timestamp_ns,
        })

    def result(self) -> dict[str, Any]:
        """The values, with a `failed_frames` entry in the output metadata.

        Raises:
            PartitionError: every requested frame failed (so a run of one damaged frame fails).
        """
        ok, failures = split_failures(self.values)
        if failures and not ok:
            key, failure = next(iter(failures.items()))
            more = f" (and {len(failures) - 1} more frames)" if len(failures) > 1 else ""
            raise PartitionError(key, f"{failure.line}{more}")
        self.context.add_output_metadata({"failed_frames": dg.MetadataValue.json({k: f.line for k, f in failures.items()})})
        return self.values
