"""Exact instance masks of a synthetic keyframe, as MASK_SCHEMA rows (no segmenter involved).

The synthetic log stores a per-pixel instance-id image per camera; each annotated instance
visible in a camera becomes one row (score 1, source "oracle", segmenter "exact", prompt = the
GT track id, box = the mask's pixel extent). Used by the 3D tests and bench/bench_3d.py to
feed lifting with perfect masks.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from cm3d_pipeline.labeling.records import MASK_SCHEMA, encode_rle
from cm3d_pipeline.sensors.reader import SceneLog
from cm3d_pipeline.sensors.records import Keyframe
from cm3d_pipeline.synth.world import instance_of_track


def instance_masks(log: SceneLog, keyframe: Keyframe, *, min_pixels: int = 30) -> pa.Table:
    """One MASK_SCHEMA row per annotated instance with at least min_pixels pixels in a camera.

    Cameras in sorted order, instances by ascending id within a camera.
    """
    gt = keyframe.annotations
    tracks = gt.column("track_id").to_pylist()
    class_of = {instance_of_track(t): c for t, c in zip(tracks, gt.column("class").to_pylist())}
    track_of = {instance_of_track(t): t for t in tracks}
    rows: dict[str, list] = {f.name: [] for f in MASK_SCHEMA}
    for cam in sorted(keyframe.instances):
        ids = log.decode_instances(keyframe, cam)
        h, w = ids.shape
        for k in np.unique(ids):
            if k == 0 or int(k) not in class_of:
                continue
            mask = ids == k
            area = int(mask.sum())
            if area < min_pixels:
                continue
            vv, uu = np.nonzero(mask)
            values = dict(scene=keyframe.scene, frame=keyframe.index, camera=cam, image_width=w, image_height=h,
                          x1=float(uu.min()), y1=float(vv.min()), x2=float(uu.max() + 1), y2=float(vv.max() + 1),
                          score=1.0, prompt=track_of[int(k)], source="oracle", segmenter="exact",
                          mask_rle=encode_rle(mask).tolist(), mask_area=area)
            values["class"] = class_of[int(k)]
            for name in rows:
                rows[name].append(values[name])
    return pa.table(rows, schema=MASK_SCHEMA)
