"""Detector training: a LiDAR CenterPoint (PointPillars) in plain PyTorch (METHOD.md section 3).

Modules: `config` (every parameter, presets), `pillars`, `backbone`, `head`, `model` (the
network), `targets`, `losses`, `decode` (its pure tensor functions), `frames` (training frames
from the label store and sensor logs), `augment`, `copy_paste`, `checkpoint`, `distributed`,
`trainer`, `predict`, `command` (`cm3d train`, `cm3d predict`). Never imports Dagster.
"""
