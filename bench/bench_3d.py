"""Per-frame time of each geometric 3D stage (6 cameras, 3 sweeps) vs the reference approach.

Synthetic scene at nuScenes-like density (~31k points per sweep, 6 cameras 1600x900, exact
masks). Ours: depth-culled projection and RLE lookups without decoding masks
(labeling/mask_points.py), chunked exact medoid with a 512-point cap, lane KD-tree built once per
scene. Reference: every point projected into each mask's camera and every mask decoded to a full
image, full pairwise-distance medoid on all masked points, and the whole map discretised again
per frame with a brute-force nearest pose. masks_to_points is timed with the configured erosion
(figure "erode_masks") and with it switched the other way. These first figures ("ms_per_frame")
run lift_frame WITHOUT the ground, motion arguments (the paper's lifting).

"asset_per_frame" times what the frame_cuboids and bev_boxes assets compute per keyframe with the
DEFAULT LabelingConfig (local ground, per-object motion, heading and centre fits, box depth):
FrameGeometry.from_log plus lift_frame, and FrameGeometry.from_log plus bev_boxes ("components"),
on every keyframe of a --keyframes scene, best of --repeats per frame, reference and fast
interleaved in one run. Reference: the straightforward versions kept beside the fast paths as
their test oracles (motion.estimate_motion_reference, shape_fit.lshape_axes_reference,
ground.estimate_ground_reference, bev._ground_height_reference / _heights_reference, the BEV
rendered in colour); the smaller savings (ground mask once per frame, one ground lookup for all
box bottoms, medoid and quantile overheads, the projection's column-wise division) are in both, so
the reference understates the old cost a little. Both paths must give identical boxes
("identical"). One torch/BLAS thread. Writes bench/results/labeling_3d.json.

    python bench/bench_3d.py [--keyframes 10] [--repeats 5]
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import sys
import tempfile
from pathlib import Path
from typing import Iterator
from unittest import mock

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench._common import best_of, write_results  # noqa: E402
from cm3d_pipeline.labeling import bev, ground, lifting, motion, shape_fit  # noqa: E402
from cm3d_pipeline.labeling.accumulate import accumulate_sweeps, keyframe_points, lidar_to_global  # noqa: E402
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


@contextlib.contextmanager
def reference_paths() -> Iterator[None]:
    """The straightforward implementations in place of the fast ones (the asset figures' reference)."""
    plain_render = bev.render_bev
    with contextlib.ExitStack() as stack:
        for target, name, value in ((lifting, "estimate_motion", motion.estimate_motion_reference),
                                    (lifting, "lshape_axes", shape_fit.lshape_axes_reference),
                                    (lifting, "estimate_ground", ground.estimate_ground_reference),
                                    (bev, "_ground_height", bev._ground_height_reference),
                                    (bev, "_heights", bev._heights_reference),
                                    (bev, "render_bev", lambda points, config, colour=True: plain_render(points, config))):
            stack.enter_context(mock.patch.object(target, name, value))
        yield


def asset_frames(num_keyframes: int, repeats: int) -> dict:
    """Per-keyframe compute of the frame_cuboids and bev_boxes assets (default switches), reference vs fast."""
    cfg = LabelingConfig()
    priors = load_shape_priors(cfg.lift.shape_priors)
    synth = SynthConfig().with_overrides(num_keyframes=num_keyframes, image_width=1600, image_height=900)
    with tempfile.TemporaryDirectory() as tmp:
        path = generate_scene(Path(tmp) / "bench_asset.mcap", synth, 5, "bench_asset")
        with SceneLog(path) as log:
            lanes = LaneIndex.build(log.lanes, cfg.lift.lane_step_m)
            frames = [(instance_masks(log, log.keyframe(i)),
                       keyframe_points(log, i, cfg.sweeps)) for i in range(num_keyframes)]

            def cuboids(i: int) -> object:  # what frame_cuboids runs per keyframe
                masks, points = frames[i]
                return lift_frame(masks, points, FrameGeometry.from_log(log, i), lanes, priors, cfg.lift,
                                  ground=cfg.ground, motion=cfg.motion).boxes

            def lidar_boxes(i: int) -> object:  # what bev_boxes runs per keyframe (assets.lifting._bev_frame)
                geo = FrameGeometry.from_log(log, i)
                return bev_boxes(frames[i][1], geo.T_global_from_lidar, cfg.bev, scene=log.scene, frame=i,
                                 timestamp_ns=geo.timestamp_ns).boxes

            with reference_paths():
                expected = [(cuboids(i), lidar_boxes(i)) for i in range(num_keyframes)]
            identical = all(cuboids(i).equals(c) and lidar_boxes(i).equals(b) for i, (c, b) in enumerate(expected))
            best = {key: np.full(num_keyframes, np.inf) for key in ("cuboids_ref", "cuboids", "bev_ref", "bev")}
            for _ in range(repeats):  # interleaved, so load from other processes hits both paths alike
                for i in range(num_keyframes):
                    with reference_paths():
                        best["cuboids_ref"][i] = min(best["cuboids_ref"][i], best_of(repeats=1, fn=lambda: cuboids(i)))
                        best["bev_ref"][i] = min(best["bev_ref"][i], best_of(repeats=1, fn=lambda: lidar_boxes(i)))
                    best["cuboids"][i] = min(best["cuboids"][i], best_of(repeats=1, fn=lambda: cuboids(i)))
                    best["bev"][i] = min(best["bev"][i], best_of(repeats=1, fn=lambda: lidar_boxes(i)))
            from_log = np.mean([best_of(lambda: FrameGeometry.from_log(log, i), repeats=repeats)
                                for i in range(num_keyframes)])
    stats = {k: {"mean": float(v.mean() * 1e3), "max": float(v.max() * 1e3)} for k, v in best.items()}
    return {
        "keyframes": num_keyframes, "masks_per_frame": float(np.mean([m.num_rows for m, _ in frames])),
        "points_per_frame": float(np.mean([len(p) for _, p in frames])), "identical": bool(identical),
        "frame_cuboids_ms": {"reference": stats["cuboids_ref"], "fast": stats["cuboids"], "target": 100.0},
        "bev_boxes_ms": {"reference": stats["bev_ref"], "fast": stats["bev"], "target": 50.0},
        "frame_geometry_from_log_ms (in both)": float(from_log * 1e3),
        "speedup": {"frame_cuboids": stats["cuboids_ref"]["mean"] / stats["cuboids"]["mean"],
                    "bev_boxes": stats["bev_ref"]["mean"] / stats["bev"]["mean"]},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keyframes", type=int, default=10, help="keyframes of the asset figures' scene")
    parser.add_argument("--repeats", type=int, default=5, help="best of this many runs per keyframe")
    args = parser.parse_args()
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
        "asset_per_frame": asset_frames(args.keyframes, args.repeats),
    }
    out = write_results("labeling_3d", figures)
    for k, v in figures.items():
        sys.stdout.write(f"{k}: {v}\n")
    sys.stdout.write(f"wrote {out}\n")


if __name__ == "__main__":
    main()
