"""Partitions: a dynamic `scene` dimension (one key per MCAP log) and `frame` (keyframe index).

Per-frame assets use FRAMES = scene x frame; the key string is `"<frame>|<scene>"` (Dagster
orders dimensions by name). Frame keys are added by the discovery sensor up to the largest
keyframe count of any registered scene, in increasing order, so `"000"..."NNN"` ranges work.
Rule for frames a scene does not have: the sensor and `cm3d demo` never launch them; a run
asked for them by hand fails with a message naming the scene's frame count when it covers a
single partition, and skips them (no stored value) when it covers a range.
"""

import dagster as dg

from assets.retries import io_asset
from cm3d_pipeline.scenes import frame_key

SCENES = dg.DynamicPartitionsDefinition(name="scene")
FRAME_KEYS = dg.DynamicPartitionsDefinition(name="frame")
FRAMES = dg.MultiPartitionsDefinition({"scene": SCENES, "frame": FRAME_KEYS})

# A frame asset's scene-level inputs: all frames of a scene <-> that scene.
SCENE_OF_FRAME = dg.MultiToSingleDimensionPartitionMapping(partition_dimension_name="scene")

# A frame asset's inputs from every frame of its own scene (the scene-level step of fused_pseudo_labels).
SCENE_FRAMES = dg.MultiPartitionMapping({
    "scene": dg.DimensionPartitionMapping("scene", dg.IdentityPartitionMapping()),
    "frame": dg.DimensionPartitionMapping("frame", dg.AllPartitionMapping()),
})

# The class dg.define_asset_job returns (the sensors' and schedules' jobs): Dagster exports the
# function, not the class, so it is taken from a throwaway call rather than from dagster._core.
AssetJob = type(dg.define_asset_job("_asset_job_type"))

# Every per-frame labeling stage carries this tag: `dagster asset materialize --select "tag:cm3d/frame_stage"`.
FRAME_STAGE_TAG = "cm3d/frame_stage"

# One run per scene covers all its frames (batched inference, models loaded once).
FRAME_BACKFILL = dg.BackfillPolicy.single_run()

def frame_partition_key(scene: str, index: int) -> dg.MultiPartitionKey:
    """The multi-partition key of a scene's keyframe."""
    return dg.MultiPartitionKey({"scene": scene, "frame": frame_key(index)})

def scene_frame_range_tags(scene: str, num_frames: int) -> dict[str, str]:
    """Run tags that select all frames of one scene as a single-run partition range."""
    return {
        "dagster/asset_partition_range_start": str(frame_partition_key(scene, 0)),
        "dagster/asset_partition_range_end": str(frame_partition_key(scene, num_frames - 1)),
    }

def register_scene_partitions(instance: dg.DagsterInstance, frame_counts: dict[str, int]) -> None:
    """Add scene keys and any frame keys they need to the instance (idempotent)."""
    have_scenes = set(instance.get_dynamic_partitions(SCENES.name))
    new_scenes = [s for s in frame_counts if s not in have_scenes]
    if new_scenes:
        instance.add_dynamic_partitions(SCENES.name, new_scenes)
    frames = missing_frame_keys(instance.get_dynamic_partitions(FRAME_KEYS.name), max(frame_counts.values(), default=0))
    if frames:
        instance.add_dynamic_partitions(FRAME_KEYS.name, frames)

def missing_frame_keys(existing: list[str], num_frames: int) -> list[str]:
    """Frame keys "000".. up to num_frames - 1 that `existing` lacks, in increasing order."""
    have = set(existing)
    return [frame_key(i) for i in range(num_frames) if frame_key(i) not in have]


def frame_asset(group_name: str, *, code_version: str, with_manifest: bool = True, deps: list[str] | None = None,
                pool: str | None = None, op_tags: dict[str, str] | None = None, **ins: dg.AssetIn):
    """The decorator of a per-frame asset: FRAMES partitions, one run per scene, and (by default)
    the scene_manifest of each frame's scene as an input, plus any other inputs and deps.
    Model stages pass the "gpu" pool and their k8s step tags (assets/placement.py).

    Every per-frame stage reads logs or the label store: transient I/O errors are retried with
    backoff, bad data fails at once (assets/retries.py).
    `code_version` is required: bump it whenever the stage's output can change
    (tests/pipeline/test_stage_versions.py fails when an output changes under the same version).
    """
    manifest = {"scene_manifest": dg.AssetIn(partition_mapping=SCENE_OF_FRAME)} if with_manifest else {}
    return io_asset(partitions_def=FRAMES, ins={**manifest, **ins}, deps=deps, code_version=code_version,
                    group_name=group_name, backfill_policy=FRAME_BACKFILL, tags={FRAME_STAGE_TAG: ""}, pool=pool, op_tags=op_tags)
