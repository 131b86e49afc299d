"""Dataset importers: each writes one cm3d MCAP log per scene (docs/importers.md).

- `cm3d_pipeline.importers.nusc_sample.import_nusc_sample`: mmdet3d nuScenes info .pkl + files.
- `cm3d_pipeline.importers.av2.import_av2`: Argoverse 2 sensor-dataset log directories.
- `cm3d_pipeline.importers.nuscenes.import_nuscenes`: a nuScenes dataroot via nuscenes-devkit.
- `cm3d_pipeline.commands.import_logs`: the `cm3d import` subcommand.

Each returns a list of `cm3d_pipeline.importers._common.ImportResult`. This package module stays
empty of imports so that `cm3d --help` does not load numpy, pyarrow or the devkit.
"""
