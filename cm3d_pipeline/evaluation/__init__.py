"""Detection evaluation: the nuScenes protocol (equal to the official devkit), a class-agnostic
variant, a Waymo-style 3D-IoU variant, and the `cm3d eval` command.

Modules, in the order data flows through them:

- `loaders`: read and validate nuScenes results / ground-truth JSON into `BoxSet`s.
- `boxset`: `BoxSet`, the columnar box container every other module works on.
- `filters`: sample alignment, the 500-box limit, class ranges, point and bike-rack filters.
- `matching`: candidate pairs and exact, vectorised greedy matching in score order.
- `nuscenes`: centre-distance matching, TP errors and metric curves per class and threshold.
- `metrics`: AP, TP errors and NDS from the curves (`DetectionMetrics`).
- `waymo`: 3D-IoU matching, AP and APH.
- `iou`: rotated BEV and 3D IoU of boxes (shared with late fusion).
- `results_json`: conversion between `BOX_SCHEMA` tables and the JSON formats.
- `runner`, `report`, `command`: the end-to-end entry point, its output and the CLI.
- `synthetic`: seeded synthetic ground truth and detections for tests and benchmarks.

This package never imports the nuScenes devkit; the tests compare against it.
"""
