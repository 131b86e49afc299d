"""Which scenes' stored labels are stale: what the relabel schedule re-runs.

A per-frame partition is stale when it is missing, was made by another code version of its
stage, with other settings or model (its `cm3d/provenance` tag, assets.provenance), or from
inputs that have changed since (the input data versions Dagster recorded on it differ from the
inputs' current ones; for a partitioned input Dagster records the sha256 of the input
partitions' versions, which is recomputed here for a run over the scene or over one frame). A few event-log queries per asset read the latest tags of all its partitions.
"""

from __future__ import annotations

import hashlib
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

import dagster as dg

from assets.partitions import frame_partition_key
from assets.provenance import PROVENANCE_TAG, stage_provenance
from resources.label_store import split_partition_key

INITIAL = "INITIAL"  # the data version Dagster records for an input never materialized
# The tags Dagster writes on every materialization (stored strings of its event log, read here
# without its private modules; tests/pipeline/test_relabel_schedule.py pins them to Dagster's).
CODE_VERSION_TAG = "dagster/code_version"
DATA_VERSION_TAG = "dagster/data_version"
INPUT_DATA_VERSION_TAG_PREFIX = "dagster/input_data_version"


def get_input_data_version_tag(input_key: dg.AssetKey) -> str:
    """The tag holding the data version an input had when this materialization read it."""
    return f"{INPUT_DATA_VERSION_TAG_PREFIX}/{input_key.to_user_string()}"


@dataclass
class SceneStaleness:
    """One scene's stale per-frame assets: asset -> {frame partition key: reason}."""

    scene: str
    stale: dict[str, dict[str, str]] = field(default_factory=dict)

    @property
    def assets(self) -> list[str]:
        return sorted(self.stale)

    def summary(self) -> str:
        """E.g. "nms_cuboids: 3 frames (code version 1 -> 2)"."""
        parts = []
        for asset in self.assets:
            reasons = sorted(set(self.stale[asset].values()))
            parts.append(f"{asset}: {len(self.stale[asset])} frames ({'; '.join(reasons)})")
        return ", ".join(parts)


def _latest_tags(instance: dg.DagsterInstance, key: dg.AssetKey, tag_keys: list[str], chunk: int = 1000) -> dict[str, dict[str, str]]:
    """The chosen tags of each partition's latest materialization of `key`.

    One indexed query for the latest storage id per partition, then the records by storage id in
    chunks (Dagster indexes only the data-version tag for per-partition queries).
    """
    latest = instance.event_log_storage.get_latest_storage_id_by_partition(key, dg.DagsterEventType.ASSET_MATERIALIZATION)
    by_id = {storage_id: partition for partition, storage_id in latest.items()}
    ids = sorted(by_id)
    out: dict[str, dict[str, str]] = {}
    for start in range(0, len(ids), chunk):
        part = ids[start:start + chunk]
        records = instance.fetch_materializations(dg.AssetRecordsFilter(asset_key=key, storage_ids=part), limit=len(part)).records
        for record in records:
            tags = (record.asset_materialization.tags or {}) if record.asset_materialization else {}
            out[by_id[record.storage_id]] = {k: tags[k] for k in tag_keys if k in tags}
    return out


def _unpartitioned_version(instance: dg.DagsterInstance, key: dg.AssetKey) -> str:
    record = instance.get_latest_data_version_record(key)
    if record is None:
        return INITIAL
    return record.asset_materialization.tags.get(DATA_VERSION_TAG, INITIAL) if record.asset_materialization else INITIAL


def stale_scenes(instance: dg.DagsterInstance, frame_assets: list[dg.AssetsDefinition], resources: dict[str, Any],
                 frames_per_scene: dict[str, int]) -> list[SceneStaleness]:
    """The scenes (of `frames_per_scene`) with at least one missing or stale per-frame partition, in order."""
    keyed = {a.key: a for a in frame_assets}
    parents = {a.key: sorted(a.asset_deps[a.key], key=str) for a in frame_assets}
    tags: dict[dg.AssetKey, dict[str, dict[str, str]]] = {}
    for key, asset_parents in parents.items():
        wanted = [CODE_VERSION_TAG, DATA_VERSION_TAG, PROVENANCE_TAG] + [get_input_data_version_tag(p) for p in asset_parents]
        tags[key] = _latest_tags(instance, key, wanted)
    other_versions: dict[dg.AssetKey, Any] = {}  # parents outside the frame assets: per scene or unpartitioned
    for asset_parents in parents.values():
        for p in asset_parents:
            if p in keyed or p in other_versions:
                continue
            scene_tags = _latest_tags(instance, p, [DATA_VERSION_TAG])
            other_versions[p] = scene_tags if scene_tags else _unpartitioned_version(instance, p)
    expected = {key: (keyed[key].code_versions_by_key.get(key), stage_provenance(key.path[-1], resources)) for key in keyed}

    def combined(versions: list[str]) -> str:  # how Dagster records the version of a partitioned input
        return hashlib.sha256("".join(versions).encode()).hexdigest()

    whole_scene: dict[tuple[dg.AssetKey, str], str] = {}  # (parent, scene) -> combined version of its frames

    def current_versions(parent: dg.AssetKey, partition: str, scene: str, num_frames: int) -> set[str]:
        """The recorded input versions that mean "unchanged": for a run over the scene's frames,
        over this one frame, or (unpartitioned, or past Dagster's partition threshold) the plain one."""
        if parent in keyed:
            versions = tags[parent]
            own = versions.get(partition, {}).get(DATA_VERSION_TAG, INITIAL)
            if (parent, scene) not in whole_scene:
                scene_keys = sorted(str(frame_partition_key(scene, i)) for i in range(num_frames))
                whole_scene[(parent, scene)] = combined(
                    [versions[k][DATA_VERSION_TAG] for k in scene_keys if DATA_VERSION_TAG in versions.get(k, {})])
            return {own, combined([own]), whole_scene[(parent, scene)]}
        value = other_versions[parent]
        if isinstance(value, dict):
            own = value.get(scene, {}).get(DATA_VERSION_TAG, INITIAL)
            return {own, combined([own])}
        return {value}

    out = []
    for scene, num_frames in frames_per_scene.items():
        found = SceneStaleness(scene)
        for key, asset_parents in parents.items():
            code, provenance = expected[key]
            for index in range(num_frames):
                partition = str(frame_partition_key(scene, index))
                have = tags[key].get(partition)
                reason = None
                if have is None:
                    reason = "missing"
                elif have.get(CODE_VERSION_TAG) != code:
                    reason = f"code version {have.get(CODE_VERSION_TAG)} -> {code}"
                elif have.get(PROVENANCE_TAG) != provenance:
                    reason = "settings or model changed"
                else:
                    changed = [p.path[-1] for p in asset_parents if have.get(get_input_data_version_tag(p), INITIAL)
                               not in current_versions(p, partition, scene, num_frames)]
                    if changed:
                        reason = f"input changed: {', '.join(changed)}"
                if reason:
                    found.stale.setdefault(key.path[-1], {})[partition] = reason
        if found.stale:
            out.append(found)
    return out


def downstream_closure(frame_assets: list[dg.AssetsDefinition], names: list[str]) -> list[dg.AssetKey]:
    """The keys of `names` and every frame asset that depends on them, directly or not."""
    children: dict[dg.AssetKey, set[dg.AssetKey]] = defaultdict(set)
    for a in frame_assets:
        for p in a.asset_deps[a.key]:
            children[p].add(a.key)
    todo = [dg.AssetKey(n) for n in names]
    seen: set[dg.AssetKey] = set()
    while todo:
        key = todo.pop()
        if key not in seen:
            seen.add(key)
            todo += children.get(key, ())
    order = [a.key for a in frame_assets]
    return [k for k in order if k in seen]


def scene_of_run(run: dg.DagsterRun) -> str | None:
    """The scene a per-scene frames run covers (from its partition range tags), or None."""
    start = run.tags.get("dagster/asset_partition_range_start") or run.tags.get("dagster/partition")
    return split_partition_key(start)[0] if start and "|" in start else None

