"""`cm3d import nusc-sample|av2|nuscenes SRC --out LOGDIR`: convert datasets to cm3d MCAP logs.

Importers are imported inside `run`, so that `cm3d --help` does not load numpy, pyarrow or the
nuScenes devkit.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the `nusc-sample`, `av2` and `nuscenes` sub-subcommands to `cm3d import`."""
    sub = parser.add_subparsers(dest="import_format", required=True, metavar="FORMAT")

    p = sub.add_parser("nusc-sample", help="an mmdet3d nuScenes info .pkl and its files (one log per scene)",
                       description="Import an mmdet3d (v1.1) nuScenes info pickle with its LiDAR and camera files.")
    p.add_argument("src", type=Path, help="the .pkl, or a folder holding exactly one")
    _common(p)
    p.add_argument("--scene-name", default=None,
                   help="scene name (default: the samples' scene_name/scene_token, else the .pkl file stem)")

    p = sub.add_parser("av2", help="Argoverse 2 sensor logs (one log per log directory)",
                       description="Import an Argoverse 2 sensor log directory, or every log under a split folder.")
    p.add_argument("src", type=Path, help="a log directory (<split>/<log_id>) or a folder of them")
    _common(p)
    p.add_argument("--keyframe-every", type=_positive_int, default=1, metavar="N",
                   help="keep every N-th annotated sweep as a keyframe (default 1: all; all sweeps are kept)")
    p.add_argument("--max-image-offset-ms", type=float, default=100.0, metavar="MS",
                   help="use a camera image for a keyframe only within this time of its sweep (default 100)")

    p = sub.add_parser("nuscenes", help="a nuScenes dataroot or extract (one log per scene)",
                       description="Import scenes of a nuScenes dataroot, or of an extract as it comes (missing sweep "
                                   "files and attribute/visibility/log/map tables are warnings; a drive without "
                                   "sample_annotation.json is imported without ground truth); lanes from the map "
                                   "expansion need nuscenes-devkit.")
    p.add_argument("src", type=Path, metavar="DATAROOT", help="folder holding <version>/, samples/, sweeps/, maps/")
    _common(p)
    p.add_argument("--version", default=None,
                   help="table folder, e.g. v1.0-mini, v1.0-trainval, v1.0-mini-extract (default: the only folder of "
                        "DATAROOT holding scene.json)")
    p.add_argument("--scenes", default=None, type=_names, metavar="NAMES",
                   help="comma-separated scene names, e.g. scene-0061,scene-0103 (default: all)")
    p.add_argument("--no-map", action="store_true", help="do not write lanes from the map expansion")
    p.add_argument("--map-margin", type=float, default=50.0, metavar="M",
                   help="keep lanes within this many metres of the scene's ego trajectory (default 50)")
    p.add_argument("--lidar", default=None, metavar="CHANNEL",
                   help="the LiDAR channel to read (default: LIDAR_TOP, else the sensor table's only lidar)")


def run(args: argparse.Namespace) -> int:
    """Run the chosen importer and print one line per log written; returns the exit code."""
    if args.import_format == "nusc-sample":
        from cm3d_pipeline.importers.nusc_sample import import_nusc_sample

        results = import_nusc_sample(args.src, args.out, scene_name=args.scene_name, overwrite=args.overwrite)
    elif args.import_format == "av2":
        from cm3d_pipeline.importers.av2 import import_av2

        results = import_av2(args.src, args.out, keyframe_every=args.keyframe_every,
                             max_image_offset_ms=args.max_image_offset_ms, overwrite=args.overwrite)
    else:
        from cm3d_pipeline.importers.nuscenes import import_nuscenes

        results = import_nuscenes(args.src, args.out, version=args.version, scenes=args.scenes,
                                  with_map=not args.no_map, map_margin_m=args.map_margin, overwrite=args.overwrite,
                                  lidar=args.lidar)
    for result in results:
        print(result.summary())
    return 0


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, metavar="LOGDIR", help="folder for the <scene>.mcap logs")
    p.add_argument("--overwrite", action="store_true", help="replace logs that already exist")


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _names(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise argparse.ArgumentTypeError("give at least one scene name")
    return names
