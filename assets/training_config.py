"""What the training assets share: their group, run configs, and how a model asset publishes its record.

Split out of assets/training.py so that the graph builder, the self-training rounds
(assets/self_training.py) and the study's recipe variants (assets/training_recipes.py) read one
definition of each.
"""

from typing import Any, Optional

import dagster as dg

from cm3d_pipeline.training.self_training import DEFAULT_SCORE_THRESHOLD

GROUP = "training"
ALL = dg.AllPartitionMapping()


class SplitRunConfig(dg.Config):
    """How training_split divides the registered scenes (budgets are the partitions of the model assets)."""

    val_fraction: float = 0.2
    val_scenes: list[str] = []
    train_scenes: list[str] = []
    seed: int = 0
    sampling: str = "uniform"


class ModelRunConfig(dg.Config):
    """One model stage's schedule on top of the shared DetectorTraining settings (a field left out keeps it)."""

    epochs: Optional[int] = None
    min_steps: Optional[int] = None
    lr_max: Optional[float] = None
    copy_paste: Optional[bool] = None  # None: the stage's default (off for pseudo-labels, on for ground truth)

    def overrides(self, copy_paste_default: bool) -> dict[str, Any]:
        """The dotted TrainingConfig overrides of this stage (None values keep the shared settings)."""
        paste = copy_paste_default if self.copy_paste is None else self.copy_paste
        return {"optim.epochs": self.epochs, "optim.min_steps": self.min_steps, "optim.lr_max": self.lr_max,
                "augment.copy_paste": paste}


class SelfTrainingRunConfig(dg.Config):
    """The self-training rule's score threshold (teacher detections kept at or above it)."""

    score_threshold: float = DEFAULT_SCORE_THRESHOLD


class DetectorEvalRunConfig(dg.Config):
    """Evaluation range cap in metres on top of the class ranges (0 = class ranges only)."""

    max_range: float = 0.0


def model_metadata(record: dict[str, Any]) -> dict[str, Any]:
    """A model asset's metadata: checkpoint, SHA-256, kind, targets, schedule, and the lineage of its init."""
    init = record["init"] or {}
    meta = {"checkpoint": dg.MetadataValue.path(record["checkpoint"]), "sha256": record["sha256"],
            "model": record.get("model", "centerpoint"), "init_sha256": init.get("sha256", ""),
            "frames": record["num_frames"], "targets": record["targets"]["asset"], "targets_sha256": record["targets"]["sha256"],
            "epochs": record["epochs"], "final_loss": float(record["final_loss"] or 0.0), "seconds": float(record["seconds"])}
    if init:  # lineage: which checkpoint (of which asset and kind) this model started from
        meta["init_checkpoint"] = dg.MetadataValue.path(init["checkpoint"])
        meta["init_asset"] = init.get("asset", "") + (f"[{init['partition']}]" if init.get("partition") else "")
        meta["init_model"] = init.get("model", "")
    return meta


def model_output(record: dict[str, Any], value: Any = None) -> dg.Output:
    """A model asset's output: its record (or `value`, e.g. {budget: record}), the checkpoint's SHA-256 as the
    data version (a re-trained teacher marks its predictions stale) and the record's metadata."""
    return dg.Output(record if value is None else value, data_version=dg.DataVersion(record["sha256"]),
                     metadata=model_metadata(record))


def round_name(base: str, r: int) -> str:
    """Round r's asset or job name: the base for round 1, suffixed `_round_<r>` from round 2."""
    return base if r == 1 else f"{base}_round_{r}"
