"""The study's recipe variants at the self-training budget: longer fine-tuning, and copy-paste 2 x 2.

Beside `finetuned_detector` (pre-training without copy-paste, fine-tuning with it, 1x schedule)
the label-efficiency study compares, at one budget (the graph's self-training budget):
- `finetuned_detector_<k>x`: the same fine-tune at k times its epochs and minimum steps (the
  lr schedule keeps its shape over the longer run), so "self-training round 1 vs training 4x as
  long" is read off one table;
- the copy-paste grid (CenterPoint only: the camera students never paste): `pasted_pretrained_detector`
  (pre-training with copy-paste on the pseudo-labels), and the fine-tunes
  `finetuned_detector_paste_off` (off / off), `pasted_finetuned_detector` (on / on) and
  `pasted_finetuned_detector_paste_off` (on / off).
They are unpartitioned (one budget each), in one job (`recipe_variants_job`), and evaluated by detector_eval.
"""

from dataclasses import dataclass
from typing import Any, Callable

import dagster as dg

from assets.placement import GPU_OP_TAGS, GPU_POOL
from assets.training_config import ALL, GROUP, ModelRunConfig, model_output
from cm3d_pipeline.training.split import TrainingSplit
from cm3d_pipeline.training.stages import GROUND_TRUTH, PSEUDO_LABELS
from resources.label_store import LabelStoreRoot
from resources.sensor_logs import SensorLogStore
from resources.training import DetectorTraining

PASTED_PRETRAINED = "pasted_pretrained_detector"
_GRID_FINETUNES = (  # asset, the pre-training it starts from (None: pretrained_detector), copy-paste in fine-tuning, what it is
    ("finetuned_detector_paste_off", None, False, "copy-paste off in pre-training and in fine-tuning"),
    ("pasted_finetuned_detector", PASTED_PRETRAINED, True, "copy-paste on in pre-training and in fine-tuning"),
    ("pasted_finetuned_detector_paste_off", PASTED_PRETRAINED, False, "copy-paste on in pre-training, off in fine-tuning"),
)


def copy_paste_finetunes() -> list[str]:
    """The copy-paste grid's fine-tune assets (the fourth combination is finetuned_detector)."""
    return [name for name, *_ in _GRID_FINETUNES]


@dataclass(frozen=True)
class Recipes:
    """Which recipe variants a training graph holds (none by default).

    Attributes:
        schedules: fine-tuning schedule multiples, ascending, starting at 1 (`finetuned_detector` itself).
        copy_paste_grid: the four combinations of copy-paste in pre-training x in fine-tuning.
    """

    schedules: tuple[int, ...] = (1,)
    copy_paste_grid: bool = False

    def __post_init__(self) -> None:
        s = self.schedules
        if not s or s[0] != 1 or any(not isinstance(k, int) for k in s) or any(b <= a for a, b in zip(s, s[1:])):
            raise ValueError(f"schedules {s!r}: whole multiples, ascending, starting at 1 (the fine-tune itself)")


@dataclass(frozen=True)
class RecipeModel:
    """A variant detector_eval reports: its asset, schedule multiple, the pre-training it starts from, its kind."""

    asset: str
    schedule: int
    pretrained: str
    variant: str  # "schedule" or "copy_paste"


def schedule_name(prefix: str, k: int) -> str:
    """The asset of the fine-tune at k times the schedule ("finetuned_detector_2x"; k = 1 is finetuned_detector)."""
    return f"{prefix}finetuned_detector" + (f"_{k}x" if k > 1 else "")


TrainFn = Callable[..., dict[str, Any]]


def recipe_assets(recipes: Recipes, budget: str, prefix: str, train: TrainFn) -> tuple[list[dg.AssetsDefinition], list[RecipeModel]]:
    """The variant assets of one model kind's graph and what detector_eval reads of them.

    `train(asset, partition, config, paste_default, targets, frames, init, sensor_logs, label_store,
    detector_training, schedule=, paste=)` is the graph's training call.
    """
    pretrained = prefix + "pretrained_detector"
    assets: list[dg.AssetsDefinition] = []
    models: list[RecipeModel] = []
    for k in recipes.schedules[1:]:
        name = schedule_name(prefix, k)
        assets.append(_finetune(name, pretrained, budget, train, schedule=k, paste=None,
                                doc=f"{pretrained} fine-tuned on the {budget} budget for {k}x finetuned_detector's epochs and steps."))
        models.append(RecipeModel(name, k, pretrained, "schedule"))
    if recipes.copy_paste_grid:
        if prefix:
            raise ValueError("the copy-paste grid is CenterPoint's: camera models train without copy-paste")
        assets.append(_pasted_pretraining(train))
        for name, init, paste, doc in _GRID_FINETUNES:
            init = init or pretrained
            assets.append(_finetune(name, init, budget, train, schedule=1, paste=paste, doc=f"{init} fine-tuned on the {budget} budget: {doc}."))
            models.append(RecipeModel(name, 1, init, "copy_paste"))
    return assets, models


def _finetune(name: str, init_key: str, budget: str, train: TrainFn, *, schedule: int, paste: bool | None,
              doc: str) -> dg.AssetsDefinition:
    @dg.asset(name=name, ins={"training_split": dg.AssetIn(), "init": dg.AssetIn(key=init_key)},
              deps=[dg.AssetDep(GROUND_TRUTH, partition_mapping=ALL)], code_version="1", group_name=GROUP, pool=GPU_POOL,
              op_tags=GPU_OP_TAGS)
    def variant(context: dg.AssetExecutionContext, config: ModelRunConfig, training_split: dict, init: dict,
                sensor_logs: SensorLogStore, label_store: LabelStoreRoot, detector_training: DetectorTraining) -> dg.Output:
        frames = TrainingSplit.from_dict(training_split).labelled[budget]
        return model_output(train(name, None, config, True, GROUND_TRUTH, frames, init, sensor_logs, label_store,
                                  detector_training, schedule=schedule, paste=paste))

    variant.__doc__ = doc
    return variant


def _pasted_pretraining(train: TrainFn) -> dg.AssetsDefinition:
    @dg.asset(name=PASTED_PRETRAINED, ins={"training_split": dg.AssetIn()}, deps=[dg.AssetDep(PSEUDO_LABELS, partition_mapping=ALL)],
              code_version="1", group_name=GROUP, pool=GPU_POOL, op_tags=GPU_OP_TAGS)
    def pasted_pretrained_detector(context: dg.AssetExecutionContext, config: ModelRunConfig, training_split: dict,
                                   sensor_logs: SensorLogStore, label_store: LabelStoreRoot,
                                   detector_training: DetectorTraining) -> dg.Output:
        """CenterPoint trained on the pseudo-labels of every train frame with copy-paste from a database of pseudo-labels."""
        frames = TrainingSplit.from_dict(training_split).train_frames
        return model_output(train(PASTED_PRETRAINED, None, config, False, PSEUDO_LABELS, frames, None, sensor_logs, label_store,
                                  detector_training, paste=True))

    return pasted_pretrained_detector
