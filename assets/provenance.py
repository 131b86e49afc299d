"""What a per-frame partition was made with, and its data version.

Each per-frame stage records, on every materialization, the digest of the settings its output
depends on (tag `cm3d/provenance`: the labeling config section, or the 2D model's backend,
weights identity, prompts and thresholds) and a data version folding in its code version,
that digest and the output's content. The relabel schedule compares the stored digests with
the current ones (`stage_provenance`), without loading any model.
"""

from __future__ import annotations

import hashlib
from importlib import resources as package_files
from typing import Any

import dagster as dg

from cm3d_pipeline.digest import content_digest, json_digest, path_identity
from resources.labeling import LabelingSettings
from resources.models import Detector2D, Segmenter

PROVENANCE_TAG = "cm3d/provenance"

_RUNTIME_ONLY = {"device", "batch_size", "sam_boxes_per_batch", "sam_points_per_batch", "grabcut_threads"}  # change speed, not the output


def _prompts_identity(detector: Detector2D) -> str:
    if detector.prompts_file:
        try:
            data = open(detector.prompts_file, "rb").read()
        except OSError:
            return f"missing:{detector.prompts_file}"
    else:
        data = package_files.files("cm3d_pipeline").joinpath("data", "prompt_synonyms.json").read_bytes()
    return hashlib.sha256(data).hexdigest()[:16]


def detector_identity(detector: Detector2D, synonym_prompts: bool = True) -> dict[str, Any]:
    """The 2D detector's backend, thresholds, weights identity and prompts: what its boxes depend on.

    `synonym_prompts` is the labeling setting the stage passes to the detector.
    """
    fields = {k: v for k, v in detector.model_dump().items() if k not in _RUNTIME_ONLY}
    fields["weights"] = path_identity(detector.weights)
    fields["synonym_prompts"] = synonym_prompts
    if detector.uses_prompts and synonym_prompts:
        fields["prompts"] = _prompts_identity(detector)
    return fields


def segmenter_identity(segmenter: Segmenter) -> dict[str, Any]:
    """The segmenter's backend, its parameters and weights identity."""
    fields = {k: v for k, v in segmenter.model_dump().items() if k not in _RUNTIME_ONLY}
    fields["weights"] = path_identity(segmenter.weights) if segmenter.backend == "sam" else ""
    return fields


# The LabelingConfig sections each 3D stage reads.
SECTIONS = {"lidar_sweeps": ("sweeps",), "frame_cuboids": ("lift", "ground", "motion"), "nms_cuboids": ("nms",),
            "bev_boxes": ("bev",),
            # fusion, then the scene step: tracks, and the motion, lane and prior settings it reads
            "fused_pseudo_labels": ("fusion", "tracks", "motion", "lift", "sweeps")}


def stage_settings(asset: str, resources: dict[str, Any]) -> dict[str, Any]:
    """The settings one per-frame stage's output depends on beyond its code and inputs.

    `resources` holds the run's "detector", "segmenter" and "labeling" (LabelingSettings), as many
    as the stage uses; missing ones are their defaults.
    """
    if asset == "camera_detections":
        labeling: LabelingSettings = resources.get("labeling") or LabelingSettings()
        return {"detector": detector_identity(resources.get("detector") or Detector2D(), labeling.config().synonym_prompts)}
    if asset == "camera_masks":
        return {"segmenter": segmenter_identity(resources.get("segmenter") or Segmenter())}
    if asset in SECTIONS:
        labeling = resources.get("labeling") or LabelingSettings()
        config = labeling.config().to_dict()
        settings: dict[str, Any] = {name: config[name] for name in SECTIONS[asset]}
        if asset == "bev_boxes" and config["bev"]["backend"] == "sam":  # SAM3D: the model's weights too
            settings["segmenter"] = segmenter_identity(resources.get("segmenter") or Segmenter())
        return settings
    return {}


def stage_provenance(asset: str, resources: dict[str, Any]) -> str:
    """The provenance digest a fresh materialization of `asset` would record with these resources."""
    return json_digest(stage_settings(asset, resources))


def versioned_output(context: dg.AssetExecutionContext, value: dict[str, Any], settings: dict[str, Any],
                     content: dict[str, Any] | None = None) -> dg.Output:
    """The stage's output with its provenance tag and a data version of (code version, settings, content).

    `content` is what the version digests when not the whole value (e.g. without local paths).
    """
    code = context.assets_def.code_versions_by_key.get(context.asset_key) or ""
    provenance = json_digest(settings)
    version = json_digest([code, provenance, content_digest(value if content is None else content)])
    return dg.Output(value, data_version=dg.DataVersion(version), tags={PROVENANCE_TAG: provenance})
