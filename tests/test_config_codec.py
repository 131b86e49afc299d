"""The one config codec: every config round-trips through JSON, and bad input names the field."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import pytest

from cm3d_pipeline import config_codec
from cm3d_pipeline.errors import ConfigValueError
from cm3d_pipeline.labeling.config import LabelingConfig, LabelingConfigError, ablation_configs
from cm3d_pipeline.synth import SynthConfig
from cm3d_pipeline.synth.config import SynthConfigError
from cm3d_pipeline.training.config import TrainingConfig, TrainingConfigError, preset_names


class _Error(ConfigValueError):
    config_name = "toy config"


@dataclass(frozen=True)
class _Inner:
    limit: float = math.inf
    names: tuple[str, ...] = ("a", "b")
    pair: tuple[float, float] = (1.0, 2.0)


@dataclass(frozen=True)
class _Outer:
    inner: _Inner = field(default_factory=_Inner)
    groups: tuple[tuple[str, ...], ...] = (("x",), ("y", "z"))
    rows: tuple[_Inner, ...] = (_Inner(),)
    per_class: dict[str, float] = field(default_factory=lambda: {"car": math.inf})
    maybe: float | None = None


def _json_round_trip(config: object) -> object:
    return config_codec.from_plain(type(config), json.loads(json.dumps(config_codec.to_plain(config))), _Error)


def test_types_come_back_from_json() -> None:
    toy = _Outer()
    plain = config_codec.to_plain(toy)
    assert plain["inner"]["limit"] == "inf" and plain["per_class"] == {"car": "inf"} and plain["groups"] == [["x"], ["y", "z"]]
    back = _json_round_trip(toy)
    assert back == toy and isinstance(back.groups[1], tuple) and isinstance(back.rows[0], _Inner)


def test_every_shipped_config_round_trips() -> None:
    configs = [LabelingConfig(), *ablation_configs().values(), SynthConfig(),
               *(TrainingConfig.preset_config(name) for name in preset_names())]
    for config in configs:
        assert type(config).from_dict(json.loads(json.dumps(config.to_dict()))) == config


def test_a_value_of_the_wrong_shape_names_its_field() -> None:
    for dotted, words in [({"inner.names": 3}, "toy config inner.names=3: must be a list"),
                          ({"per_class": 5}, "toy config per_class=5: must be an object"),
                          ({"inner": {"pair": [1, 2, 3]}}, "toy config inner.pair=[1, 2, 3]: must have 2 values"),
                          ({"nope.deeper": 1}, "toy config nope.deeper=1: unknown field")]:
        with pytest.raises(_Error) as info:
            config_codec.with_overrides(_Outer(), _Error, **dotted)
        assert str(info.value) == words


def test_dotted_overrides_reach_any_depth_and_keep_the_rest() -> None:
    toy = config_codec.with_overrides(_Outer(), _Error, **{"inner.pair": [3, 4], "maybe": 0.5})
    assert toy.inner.pair == (3, 4) and toy.maybe == 0.5 and toy.inner.names == ("a", "b")
    assert LabelingConfig().with_overrides(**{"nms.enabled": False}).nms.enabled is False


@pytest.mark.parametrize(("call", "message"), [
    (lambda: LabelingConfig().with_overrides(**{"nms.nope": 1}), "labeling config nms.nope=1: unknown field"),
    (lambda: LabelingConfig.from_dict({"lift": 3}), "labeling config lift=3: must be an object"),
    (lambda: TrainingConfig().with_overrides(**{"grid.pillar_size_m": [0.2]}), "training config grid.pillar_size_m=[0.2]: must have 2 values"),
    (lambda: TrainingConfig().with_overrides(**{"optim": {"epochs": 1, "bogus": 2}}), "training config optim.bogus=2: unknown field"),
    (lambda: SynthConfig.from_dict({"camera": {"rig": [{"nope": 1}]}}), "synthetic-scene config: camera.rig[0].nope=1: unknown field"),
])
def test_bad_input_names_the_config_and_the_field(call, message: str) -> None:
    with pytest.raises((LabelingConfigError, TrainingConfigError, SynthConfigError)) as info:
        call()
    assert str(info.value) == message
