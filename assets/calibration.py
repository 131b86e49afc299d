"""The late-fusion score calibration, fitted on held-out scenes and stored as a versioned artifact."""

from typing import Literal

import dagster as dg

from cm3d_pipeline.failures import FrameFailure
from cm3d_pipeline.labeling.calibration_fit import fit_on_frames
from cm3d_pipeline.labelstore import LabelStore
from resources.label_store import LabelStoreRoot


class CalibrationConfig(dg.Config):
    """Which scenes are held out for fitting (their ground truth must not be evaluated), and how."""

    held_out_scenes: list[str]
    method: Literal["temperature", "linear"] = "temperature"


@dg.asset(deps=["bev_boxes", "ground_truth_boxes"], code_version="1", group_name="labeling_3d")
def fusion_calibration(
    context: dg.AssetExecutionContext, config: CalibrationConfig, label_store: LabelStoreRoot
) -> dict:
    """Score calibration of the LiDAR-only boxes (JSON `cm3d.score_calibration`, versioned).

    Reads the held-out scenes' frames from the label store directly (not one input per frame).
    Use it with the 3D stages' override {"fusion.calibration_path": "<labels>/fusion_calibration/all.json"}.
    """
    if not config.held_out_scenes:
        raise dg.Failure("name the held-out scenes (with ground truth, not used for evaluation) in held_out_scenes")
    store: LabelStore = label_store.store
    pairs = []
    for scene in config.held_out_scenes:
        frames = store.frames("bev_boxes", scene)
        if not frames:
            raise dg.Failure(f"scene {scene}: bev_boxes is not materialized")
        read = [(store.read("bev_boxes", scene, f), store.read("ground_truth_boxes", scene, f)) for f in frames]
        pairs += [(b, g) for b, g in read if not isinstance(b, FrameFailure)]  # frames that failed alone teach nothing
    calibration = fit_on_frames(pairs, tuple(config.held_out_scenes), method=config.method)
    context.add_output_metadata({"method": calibration.method, "parameter": calibration.parameter,
                                 "boxes": calibration.num_samples, "loss": calibration.loss, "frames": len(pairs),
                                 "artifact": dg.MetadataValue.path(str(store.root / "fusion_calibration" / "all.json"))})
    return calibration.to_dict()
