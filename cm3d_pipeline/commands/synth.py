"""`cm3d synth`: write seeded synthetic scenes as cm3d MCAP logs.

    cm3d synth --out DIR [--scenes N] [--seed S] [--keyframes K]
               [--image-width W --image-height H] [--overwrite]

Heavy imports (OpenCV, foxglove) happen inside `run`, so `cm3d --help` stays fast.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the `synth` options to its subparser."""
    parser.add_argument("--out", type=Path, required=True, help="directory for the <scene>.mcap logs")
    parser.add_argument("--scenes", type=int, default=2, help="number of scenes (default 2)")
    parser.add_argument("--seed", type=int, default=0, help="run seed; scene i uses a seed derived from it (default 0)")
    parser.add_argument("--keyframes", type=int, default=None, help="keyframes per scene (default 6)")
    parser.add_argument("--image-width", type=int, default=None, help="camera image width in pixels (default 800)")
    parser.add_argument("--image-height", type=int, default=None, help="camera image height in pixels (default 450)")
    parser.add_argument("--overwrite", action="store_true", help="replace existing logs")


def run(args: argparse.Namespace) -> int:
    """Generate the scenes and print one line per log written; returns the exit code."""
    from cm3d_pipeline.synth.config import SynthConfig
    from cm3d_pipeline.synth.generate import generate_scenes

    config = SynthConfig().with_overrides(num_keyframes=args.keyframes, image_width=args.image_width,
                                          image_height=args.image_height)
    paths = generate_scenes(args.out, args.scenes, seed=args.seed, config=config, overwrite=args.overwrite)
    for path in paths:
        print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
    print(f"{len(paths)} synthetic scene(s) in {args.out}")
    return 0
