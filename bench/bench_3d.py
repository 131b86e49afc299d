"""Per-frame time of each geometric 3D stage (6 cameras, 3 sweeps) vs the reference approach.

Synthetic scene at nuScenes-like density (~31k points per sweep, 6 cameras 1600x900, exact
masks). Ours: depth-culled projection and RLE lookups without decoding masks
(labeling/mask_points.py), chunked exact medoid with a 512-point cap, lane KD-tree built once per
scene. Reference: every point projected into each mask's camera and every mask decoded to a full
image, full pairwise-distance medoid on all masked points, and the whole map discretised again
per frame with a brute-force nearest pose. masks_to_points is timed with the configured erosion
(figure "erode_masks") and with it switched the other way. One torch/BLAS thread. Writes
bench/results/labeling_3d.json. Run: python bench/bench_3d.py
"""

from __future__ import annotations

import dataclasses
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench._common import best_of, write_results  # noqa: E402
from cm3d_pipeline.labeling.accumulate import accumulate_sweeps, lidar_to_global  # noqa: E402
from cm3d_pipeline.labeling.bev import bev_boxes  # noqa: E402
from cm3d_pipeline.labeling.config import LabelingConfig  # noqa: E402
from cm3d_pipeline.labeling.instance_masks import instance_masks  # noqa: E402
from cm3d_pipeline.labeling.lanes import LaneIndex, nearest_lane_yaw_bruteforce  # noqa: E402
from cm3d_pipeline.labeling.lifting import FrameGeometry, lift_frame  # noqa: E402
from cm3d_pipeline.labeling.mask_points import mask_point_groups, mask_point_groups_full_decode  # noqa: E402
from cm3d_pipeline.labeling.medoid import medoid_index, medoid_index_dense  # noqa: E402
from cm3d_pipeline.labeling.nms3d import nms_3d  # noqa: E402
from cm3d_pipeline.labeling.priors import load_shape_priors  # noqa: E402
from cm3d_pipeline.sensors.reader import SceneLog  # noqa: E402
from cm3d_pipeline.synth.config import SynthConfig  # noqa: E402
from cm3d_pipeline.synth.generate import generate_scene  # noqa: E402


def main() -> None:
    torch.set_num_threads(1)
    cfg = LabelingConfig()
    with tempfile.TemporaryDirectory() as tmp:
        path = generate_scene(Path(tmp) / "bench.mcap", SynthConfig().with_overrides(num_keyframes=2, image_width=1600, image_height=900), 5, "bench")
        with SceneLog(path) as log:
            frame = log.keyframe(1)
            masks = instance_masks(log, frame)
            sweeps = log.sweeps(1, 3)
            lanes = log.lanes
    geo = FrameGeometry.from_keyframe(frame)
    priors = load_shape_priors()
    index = LaneIndex.build(lanes)
    pts = accumulate_sweeps(sweeps, frame.T_ego_from_lidar)
    lifted = lift_frame(masks, pts, geo, index, priors, cfg.lift)
    pg = lidar_to_global(pts, geo.T_global_from_lidar)
    cams, poses = geo.cameras, geo.T_global_from_ego_at_camera
    other = dataclasses.replace(cfg.lift, erode_masks=not cfg.lift.erode_masks)
    groups, _ = mask_point_groups(masks, pg, cams, poses, cfg.lift)
    groups = [g for g in groups if g is not None]
    xy = np.stack([lifted.boxes.column("x").to_numpy(), lifted.boxes.column("y").to_numpy()], 1)
    ms = {
        "accumulate_3_sweeps": best_of(lambda: accumulate_sweeps(sweeps, frame.T_ego_from_lidar), repeats=10),
        "lift_frame_total": best_of(lambda: lift_frame(masks, pts, geo, index, priors, cfg.lift), repeats=10),
        "  masks_to_points": best_of(lambda: mask_point_groups(masks, pg, cams, poses, cfg.lift), repeats=10),
        f"  masks_to_points_erode_{'off' if cfg.lift.erode_masks else 'on'} (not in total)":
            best_of(lambda: mask_point_groups(masks, pg, cams, poses, other), repeats=10),
        "  medoids_capped": best_of(lambda: [medoid_index(pg[g], max_points=cfg.lift.medoid_max_points) for g in groups], repeats=10),
        "  lane_query": best_of(lambda: index.query(xy)),
        "nms": best_of(lambda: nms_3d(lifted.boxes, cfg.nms.thresholds_m2), repeats=10),
        "bev_boxes_components": best_of(lambda: bev_boxes(pts, geo.T_global_from_lidar, cfg.bev)),
        "lane_index_build_per_scene": best_of(lambda: LaneIndex.build(lanes)),
    }
    ref = {
        "masks_to_points_full_decode": best_of(lambda: mask_point_groups_full_decode(masks, pg, cams, poses, cfg.lift), repeats=3),
        "medoids_full_pairwise": best_of(lambda: [medoid_index_dense(pg[g]) for g in groups], repeats=3),
        "lane_discretise_map_per_frame": best_of(lambda: nearest_lane_yaw_bruteforce(lanes, xy), repeats=3),
    }
    ms = {k.strip(): v * 1e3 for k, v in ms.items()}
    ref = {k: v * 1e3 for k, v in ref.items()}
    geometric = ms["accumulate_3_sweeps"] + ms["lift_frame_total"] + ms["nms"]
    ref_total = (geometric - ms["masks_to_points"] - ms["medoids_capped"] - ms["lane_query"]
                 + ref["masks_to_points_full_decode"] + ref["medoids_full_pairwise"] + ref["lane_discretise_map_per_frame"])
    figures = {
        "frame": {"points": int(len(pts)), "masks": masks.num_rows, "boxes": lifted.boxes.num_rows, "cameras": 6, "sweeps": 3,
                  "largest_mask_points": int(max(len(g) for g in groups)), "lanes": len(lanes), "erode_masks": cfg.lift.erode_masks},
        "ms_per_frame": ms, "reference_ms_per_frame": ref,
        "geometric_total_ms (accumulate + lift + nms)": geometric, "reference_geometric_total_ms": ref_total,
        "speedup_vs_reference": ref_total / geometric, "target_ms": 50.0,
    }
    out = write_results("labeling_3d", figures)
    for k, v in figures.items():
        sys.stdout.write(f"{k}: {v}\n")
    sys.stdout.write(f"wrote {out}\n")


if __name__ == "__main__":
    main()
