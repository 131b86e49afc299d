"""Seeded synthetic driving scenes with exact ground truth, written as cm3d MCAP logs.

See docs/synthetic-world.md. Public API (importing this package is cheap; each name loads its
module on first use, so `cm3d --help`, which imports `cm3d_pipeline.commands.synth`, does not
pay for OpenCV and the MCAP writer):

    SynthConfig                                   cm3d_pipeline.synth.config
    build_scene(config, seed, name) -> SyntheticScene
    write_scene(scene, path, overwrite=False) -> Path
    generate_scene(path, config, seed, name) -> Path
    generate_scenes(out_dir, num_scenes, seed, config) -> list[Path]
                                                  cm3d_pipeline.synth.generate
    SyntheticScene, track_id_for, instance_of_track
                                                  cm3d_pipeline.synth.world
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from cm3d_pipeline.synth.config import SynthConfig
    from cm3d_pipeline.synth.generate import build_scene, generate_scene, generate_scenes, write_scene
    from cm3d_pipeline.synth.world import SyntheticScene, instance_of_track, track_id_for

_HOMES = {
    "SynthConfig": "cm3d_pipeline.synth.config",
    "build_scene": "cm3d_pipeline.synth.generate",
    "write_scene": "cm3d_pipeline.synth.generate",
    "generate_scene": "cm3d_pipeline.synth.generate",
    "generate_scenes": "cm3d_pipeline.synth.generate",
    "SyntheticScene": "cm3d_pipeline.synth.world",
    "track_id_for": "cm3d_pipeline.synth.world",
    "instance_of_track": "cm3d_pipeline.synth.world",
}

__all__ = sorted(_HOMES)


def __getattr__(name: str) -> Any:
    if name not in _HOMES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(_HOMES[name]), name)
    globals()[name] = value
    return value
