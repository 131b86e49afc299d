"""Sanity checks of one keyframe's stored labels: 3D boxes, 2D detections, masks, NMS subsets, points.

Pure numpy/pyarrow functions, each returning a list of `Problem` rows (empty = the data passes),
for the Dagster layer to wrap as asset checks. Rules run over whole columns; Python loops only
format the problems found. Each function's docstring lists its rules and thresholds, and which
values are legitimately NaN (unknown velocities) or empty (masks).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from numpy.typing import ArrayLike, NDArray

from cm3d_pipeline.classes import CLASSES
from cm3d_pipeline.geometry import wrap_angle
from cm3d_pipeline.labeling.priors import ShapePriors

BOX_FLOAT_COLUMNS = ("x", "y", "z", "length", "width", "height", "yaw", "score")
VELOCITY_COLUMNS = ("vx", "vy")
SIZE_COLUMNS = ("length", "width", "height")
SUBSET_COLUMNS = ("x", "y", "z", "length", "width", "height", "yaw")
PIXEL_COLUMNS = ("x1", "y1", "x2", "y2")
DETECTION_COLUMNS = PIXEL_COLUMNS + ("image_width", "image_height", "camera", "class", "score")
MASK_COLUMNS = ("mask_rle", "mask_area")
_MAX_PAIRS = 250_000  # output x input box pairs compared at once by check_subset (x 7 float64)


@dataclass(frozen=True)
class Problem:
    """One broken rule: the row (-1 for the whole table), the field, and a message naming row, class and value."""

    row: int
    field: str
    message: str


def describe(problems: Sequence[Problem], *, asset: str, scene: str, frame: int, limit: int = 5) -> str:
    """One line naming the asset, scene, frame, the number of problems and the first `limit` of them."""
    head = f"{asset} {scene} frame {frame}"
    if not problems:
        return f"{head}: no problems"
    shown = "; ".join(p.message for p in problems[:limit])
    more = f"; and {len(problems) - limit} more" if len(problems) > limit else ""
    return f"{head}: {len(problems)} problem{'' if len(problems) == 1 else 's'}: {shown}{more}"


def check_boxes(
    table: pa.Table,
    *,
    ego_xyz: ArrayLike,
    max_range_m: float,
    ground_z: float | ArrayLike,
    ground_tolerance_m: float = 1.0,
    floating_tolerance_m: float = 5.0,
    max_grade: float = 0.0,
    priors: ShapePriors | Mapping[str, Sequence[float]] | None = None,
    size_factor: float = 3.0,
    classes: Iterable[str] | None = None,
) -> list[Problem]:
    """Problems of a BOX_SCHEMA table (global frame), sorted by row.

    Rules: x, y, z, length, width, height, yaw and score finite, score >= 0; vx, vy (when
    present) not infinite, NaN allowed (unknown velocity: nuScenes/AV2 ground truth, readers
    of results JSON; pseudo-labels store 0); sizes > 0; BEV centre distance from the ego at most
    max_range_m; bottom (z - height / 2) not below ground_z - ground_tolerance_m nor above
    ground_z + floating_tolerance_m (a floating box), both widened by max_grade x BEV distance;
    length, width, height within [prior / size_factor, prior * size_factor] for classes with a
    prior; class in `classes`. A non-finite or non-positive value is reported once: the rules
    that would use it skip that box.

    Args:
        ego_xyz: (>=2,) ego (LiDAR) position, global frame, metres; only x, y are used.
        ground_z: ground height, global frame, metres: a scalar (the ego's ground) or (B,) per box.
        max_grade: road slope allowed between the ego and a box (0.05 = 5 %). 0 holds for the
            nuScenes sample (its ego z is 0 everywhere); the AV2 snippet's city frame needs 0.032.
        priors: what load_shape_priors returns, or class -> (w, l, h) metres; None skips sizes.
        classes: allowed class names; None means the 10 detection classes (pass
            (*CLASSES, "object") for the class-agnostic bev_boxes).

    Raises:
        ValueError: size_factor <= 1 or ground_z of another length than the table.
    """
    if not size_factor > 1:
        raise ValueError(f"size_factor must be > 1, got {size_factor}")
    missing = _missing(table, BOX_FLOAT_COLUMNS + ("class",))
    if missing:
        return missing
    cls = _strings(table, "class")
    col = {name: _floats(table, name) for name in BOX_FLOAT_COLUMNS}
    problems: list[Problem] = []

    def add(bad: NDArray, field: str, what: Callable[[int], str]) -> None:
        problems.extend(Problem(int(r), field, f"box {r} ({cls[r]}) {what(r)}") for r in np.flatnonzero(bad))

    for name, v in col.items():
        add(~np.isfinite(v), name, lambda r, name=name, v=v: f"{name} {v[r]} is not finite")
    add(col["score"] < 0, "score", lambda r: f"score {col['score'][r]:.3g} is negative")
    for name in (n for n in VELOCITY_COLUMNS if n in table.column_names):
        v = _floats(table, name)
        add(np.isinf(v), name, lambda r, name=name, v=v: f"{name} {v[r]} is infinite (NaN, unknown, is allowed)")
    for name in SIZE_COLUMNS:
        v = col[name]
        add(v <= 0, name, lambda r, name=name, v=v: f"{name} {v[r]:.3g} m is not positive")

    ego = np.asarray(ego_xyz, dtype=np.float64).reshape(-1)
    dist = np.hypot(col["x"] - ego[0], col["y"] - ego[1])
    add(dist > max_range_m, "xy", lambda r: f"is {dist[r]:.1f} m from the ego (BEV), beyond {max_range_m:g} m")

    ground = np.broadcast_to(np.asarray(ground_z, dtype=np.float64), (table.num_rows,))
    bottom = col["z"] - col["height"] / 2
    slack = max_grade * np.nan_to_num(dist)
    below, above = ground - bottom, bottom - ground
    sized = col["height"] > 0
    add(sized & (below > ground_tolerance_m + slack), "z", lambda r: f"bottom z {bottom[r]:.2f} m is "
        f"{below[r]:.2f} m below the ground {ground[r]:.2f} m (tolerance {ground_tolerance_m + slack[r]:.3g} m)")
    add(sized & (above > floating_tolerance_m + slack), "z", lambda r: f"bottom z {bottom[r]:.2f} m is "
        f"{above[r]:.2f} m above the ground {ground[r]:.2f} m (at most {floating_tolerance_m + slack[r]:.3g} m)")

    if priors is not None:
        prior = _prior_lwh(priors, cls)
        for k, name in enumerate(SIZE_COLUMNS):
            v, p = col[name], prior[:, k]
            add((v > 0) & ((v < p / size_factor) | (v > p * size_factor)), name, lambda r, name=name, v=v, p=p:
                f"{name} {v[r]:.3g} m is outside [{p[r] / size_factor:.3g}, {p[r] * size_factor:.3g}] m "
                f"(prior {p[r]:.3g} m x/÷ {size_factor:g})")

    valid = CLASSES if classes is None else tuple(classes)
    add(~np.isin(cls, np.asarray(valid, dtype=object)), "class", lambda r: f"class {cls[r]!r} is not valid")
    return sorted(problems, key=lambda p: p.row)


def check_detections(
    table: pa.Table,
    image_sizes: Mapping[str, tuple[int, int]] | None = None,
    classes: Iterable[str] | None = None,
    *,
    edge_tolerance_px: float = 1.0,
) -> list[Problem]:
    """Problems of a DETECTION_SCHEMA table (pixels of the stored images), sorted by row.

    Rules: x1, y1, x2, y2 finite with x1 < x2 and y1 < y2; the row's image size positive and
    equal to image_sizes[camera] where given; the box inside [0, width] x [0, height] of that
    size (image_sizes where it has the camera, else the row's) within edge_tolerance_px;
    score in [0, 1]; class in `classes` (None: the 10 detection classes).

    Args:
        image_sizes: camera -> (width, height) pixels of the stored image (CameraView.size order).
    """
    missing = _missing(table, DETECTION_COLUMNS)
    if missing:
        return missing
    return sorted(_detection_problems(table, image_sizes, classes, edge_tolerance_px, "detection"), key=lambda p: p.row)


def check_masks(
    table: pa.Table,
    image_sizes: Mapping[str, tuple[int, int]] | None = None,
    classes: Iterable[str] | None = None,
    *,
    edge_tolerance_px: float = 1.0,
    box_tolerance_px: float | None = None,
) -> list[Problem]:
    """Problems of a MASK_SCHEMA table: check_detections' rules plus the RLE's, sorted by row.

    RLE rules: mask_rle not null, no negative run, runs summing to exactly image_width x
    image_height of the row; mask_area equal to the decoded foreground pixel count. An empty
    mask is allowed: GrabCut may return none and a sub-pixel box fills no pixel centre; lifting
    reports such masks as "no_points". With box_tolerance_px, every foreground pixel centre must
    also lie in the row's box enlarged by that many pixels (found from the runs, no decoding).
    Off by default: SAM's box-prompted masks are not clipped to their box.
    """
    missing = _missing(table, DETECTION_COLUMNS + MASK_COLUMNS)
    if missing:
        return missing
    problems = _detection_problems(table, image_sizes, classes, edge_tolerance_px, "mask")
    problems += _rle_problems(table, box_tolerance_px)
    return sorted(problems, key=lambda p: p.row)


def check_subset(output: pa.Table, inputs: pa.Table, atol: float = 1e-6) -> list[Problem]:
    """Rows of `output` (e.g. nms_cuboids) equal to no row of `inputs` (e.g. frame_cuboids).

    A row matches an input row of the same class whose x, y, z, length, width, height and yaw
    (compared modulo 2 pi) all lie within atol. Problems have field "row"; a NaN row never
    matches. Compared per class by broadcasting, in chunks of output rows.
    """
    missing = [Problem(-1, p.field, f"output {p.message}") for p in _missing(output, SUBSET_COLUMNS + ("class",))]
    missing += [Problem(-1, p.field, f"input {p.message}") for p in _missing(inputs, SUBSET_COLUMNS + ("class",))]
    if missing:
        return missing
    out_cls, in_cls = _strings(output, "class"), _strings(inputs, "class")
    out = np.stack([_floats(output, c) for c in SUBSET_COLUMNS], 1)
    inp = np.stack([_floats(inputs, c) for c in SUBSET_COLUMNS], 1)
    found = np.zeros(len(out), dtype=bool)
    counts: dict[str, int] = {}
    for name in np.unique(out_cls):  # one step per class, not per box
        rows, cand = np.flatnonzero(out_cls == name), inp[in_cls == name]
        counts[name] = len(cand)
        step = max(1, _MAX_PAIRS // max(1, len(cand)))
        for s in range(0, len(rows) if len(cand) else 0, step):
            r = rows[s:s + step]
            diff = np.abs(out[r, None, :] - cand[None, :, :])  # (chunk, M, 7)
            diff[..., 6] = np.abs(wrap_angle(out[r, None, 6] - cand[None, :, 6]))
            found[r] = (diff <= atol).all(axis=2).any(axis=1)
    return [Problem(int(r), "row", f"box {r} ({out_cls[r]}) at ({out[r, 0]:.2f}, {out[r, 1]:.2f}, {out[r, 2]:.2f}) m "
                    f"equals none of the {counts[out_cls[r]]} input boxes of its class")
            for r in np.flatnonzero(~found)]


def check_points(points: ArrayLike) -> list[Problem]:
    """Problems of a lidar_sweeps array: not (N, 5) float, or non-finite values.

    One problem per column with non-finite values (row = its first such point), so the list
    stays short for a corrupt sweep of 10^5 points.
    """
    # lidar_sweeps' column names; imported here since accumulate pulls in the sensor-log readers
    from cm3d_pipeline.labeling.accumulate import POINT_COLUMNS

    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != len(POINT_COLUMNS):
        expected = f"(N, {len(POINT_COLUMNS)}) columns {', '.join(POINT_COLUMNS)}"
        return [Problem(-1, "shape", f"points have shape {arr.shape}, expected {expected}")]
    if not np.issubdtype(arr.dtype, np.floating):
        return [Problem(-1, "dtype", f"points have dtype {arr.dtype}, expected a float type")]
    bad = ~np.isfinite(arr)
    problems = []
    for k in np.flatnonzero(bad.any(axis=0)):
        first, count = int(np.argmax(bad[:, k])), int(bad[:, k].sum())
        problems.append(Problem(first, POINT_COLUMNS[k], f"{count} point{'s have' if count != 1 else ' has'} a "
                                f"non-finite {POINT_COLUMNS[k]} (first: point {first}, {arr[first, k]})"))
    return problems


def _missing(table: pa.Table, names: Iterable[str]) -> list[Problem]:
    return [Problem(-1, name, f"table has no column {name!r}") for name in names if name not in table.column_names]


def _floats(table: pa.Table, name: str) -> NDArray:
    """A column as float64, nulls as NaN."""
    column = pc.fill_null(table.column(name).cast(pa.float64()), float("nan"))
    return np.asarray(column.to_numpy(), dtype=np.float64)


def _strings(table: pa.Table, name: str) -> NDArray:
    """A string column as an object array, nulls as ""."""
    return np.asarray(pc.fill_null(table.column(name), "").to_numpy(zero_copy_only=False), dtype=object)


def _prior_lwh(priors: ShapePriors | Mapping[str, Sequence[float]], cls: NDArray) -> NDArray:
    """(B, 3) prior length, width, height per box; NaN for classes without a prior."""
    wlh = priors.wlh_m if isinstance(priors, ShapePriors) else priors
    names, inverse = np.unique(cls.astype(str), return_inverse=True)
    table = np.full((len(names), 3), np.nan)
    for i, name in enumerate(names):  # one step per class
        if name in wlh:
            width, length, height = (float(v) for v in wlh[name])
            table[i] = (length, width, height)
    return table[inverse.reshape(-1)]


def _detection_problems(table: pa.Table, image_sizes: Mapping[str, tuple[int, int]] | None,
                        classes: Iterable[str] | None, tol: float, noun: str) -> list[Problem]:
    cls, cam = _strings(table, "class"), _strings(table, "camera")
    xy = {name: _floats(table, name) for name in PIXEL_COLUMNS}
    row_w, row_h = _floats(table, "image_width"), _floats(table, "image_height")
    problems: list[Problem] = []

    def add(bad: NDArray, field: str, what: Callable[[int], str]) -> None:
        rows = np.flatnonzero(bad)
        problems.extend(Problem(int(r), field, f"{noun} {r} ({cls[r]}, {cam[r]}) {what(r)}") for r in rows)

    for name, v in xy.items():
        add(~np.isfinite(v), name, lambda r, name=name, v=v: f"{name} {v[r]} is not finite")
    for lo, hi in (("x1", "x2"), ("y1", "y2")):
        a, b = xy[lo], xy[hi]
        add(a >= b, hi, lambda r, lo=lo, hi=hi, a=a, b=b: f"{lo} {a[r]:.1f} px is not below {hi} {b[r]:.1f} px")
    positive = (row_w > 0) & (row_h > 0)
    add(~positive, "image_width", lambda r: f"image size {row_w[r]:g} x {row_h[r]:g} px is not positive")

    width, height = row_w.copy(), row_h.copy()
    if image_sizes:
        known = np.array([c in image_sizes for c in cam], dtype=bool)
        sizes = np.array([image_sizes.get(c, (np.nan, np.nan)) for c in cam], dtype=np.float64)
        width[known], height[known] = sizes[known, 0], sizes[known, 1]
        differs = known & positive & ((row_w != width) | (row_h != height))
        add(differs, "image_width", lambda r: f"image size {row_w[r]:g} x {row_h[r]:g} px differs from the log's "
            f"{cam[r]} image, {width[r]:g} x {height[r]:g} px")
    limits = {"x1": width, "x2": width, "y1": height, "y2": height}
    for name, v in xy.items():
        lim = limits[name]
        add((lim > 0) & ((v < -tol) | (v > lim + tol)), name, lambda r, name=name, v=v, lim=lim:
            f"{name} {v[r]:.1f} px is outside the image's [0, {lim[r]:g}] px (tolerance {tol:g} px)")
    score = _floats(table, "score")
    add(~((score >= 0) & (score <= 1)), "score", lambda r: f"score {score[r]:.3g} is outside [0, 1]")
    valid = CLASSES if classes is None else tuple(classes)
    add(~np.isin(cls, np.asarray(valid, dtype=object)), "class", lambda r: f"class {cls[r]!r} is not valid")
    return problems


def _rle_problems(table: pa.Table, box_tolerance_px: float | None) -> list[Problem]:
    """RLE rules of check_masks, from the runs' offsets and values without decoding any mask."""
    cls, cam = _strings(table, "class"), _strings(table, "camera")
    rle = table.column("mask_rle").combine_chunks()
    n = len(rle)
    offsets = rle.offsets.to_numpy(zero_copy_only=False).astype(np.int64)
    runs = rle.values.to_numpy(zero_copy_only=False).astype(np.int64)[offsets[0]:offsets[-1]]
    offsets = offsets - offsets[0]
    lengths = np.diff(offsets)
    row_of = np.repeat(np.arange(n), lengths)
    fg_run = (np.arange(len(runs)) - offsets[:-1][row_of]) % 2 == 1  # runs alternate, background first

    def per_row(values: NDArray) -> NDArray:
        return np.bincount(row_of, weights=values, minlength=n)

    total, area = per_row(runs), per_row(np.where(fg_run, runs, 0))
    negative = per_row(runs < 0) > 0
    width, height = _floats(table, "image_width"), _floats(table, "image_height")
    stored_area = _floats(table, "mask_area")
    null = rle.is_null().to_numpy(zero_copy_only=False)
    problems: list[Problem] = []

    def add(bad: NDArray, field: str, what: Callable[[int], str]) -> None:
        problems.extend(Problem(int(r), field, f"mask {r} ({cls[r]}, {cam[r]}) {what(r)}") for r in np.flatnonzero(bad))

    add(null, "mask_rle", lambda r: "mask_rle is null")
    add(~null & negative, "mask_rle", lambda r: "mask_rle has a negative run length")
    bad_sum = ~null & ~negative & (total != width * height)
    add(bad_sum, "mask_rle", lambda r: f"mask_rle runs sum to {total[r]:.0f} px, expected {width[r]:g} x "
        f"{height[r]:g} = {width[r] * height[r]:.0f}")
    decodable = ~null & ~negative & ~bad_sum
    add(decodable & (stored_area != area), "mask_area",
        lambda r: f"mask_area {stored_area[r]:.0f} px differs from the {area[r]:.0f} foreground pixels of mask_rle")
    if box_tolerance_px is not None:
        extent = _foreground_extent(runs, fg_run & decodable[row_of], row_of, offsets, height, n)
        box = np.stack([_floats(table, c) for c in PIXEL_COLUMNS], 1)
        t = box_tolerance_px
        # pixel u covers [u, u + 1); it is inside a box when its centre is (as segmenters.box_masks fills)
        outside = (extent[:, 0] + 0.5 < box[:, 0] - t) | (extent[:, 1] + 0.5 < box[:, 1] - t)
        outside |= (extent[:, 2] - 0.5 > box[:, 2] + t) | (extent[:, 3] - 0.5 > box[:, 3] + t)
        add(decodable & outside, "mask_rle", lambda r: f"mask pixels span x [{extent[r, 0]:.0f}, {extent[r, 2]:.0f}), "
            f"y [{extent[r, 1]:.0f}, {extent[r, 3]:.0f}) px, outside its box [{box[r, 0]:.1f}, {box[r, 1]:.1f}, "
            f"{box[r, 2]:.1f}, {box[r, 3]:.1f}] px enlarged by {t:g} px")
    return problems


def _foreground_extent(runs: NDArray, fg_run: NDArray, row_of: NDArray, offsets: NDArray, height: NDArray,
                       n: int) -> NDArray:
    """(n, 4) pixel extent [u_min, v_min, u_max + 1, v_max + 1] of each mask's foreground runs in `fg_run` (NaN: none).

    Runs are column-major: flat index i is pixel (u, v) = (i // H, i % H). A run spanning more
    than one column covers every row of the image, so its v-extent is [0, H).
    """
    start = np.cumsum(runs) - runs
    start -= np.concatenate([[0], np.cumsum(runs)])[offsets[:-1]][row_of]  # flat index within its own mask
    keep = fg_run & (runs > 0)
    r, h = row_of[keep], height[row_of[keep]]
    first, last = start[keep], start[keep] + runs[keep] - 1
    u0, v0, u1, v1 = first // h, first % h, last // h, last % h
    one_column = u0 == u1
    out = np.full((n, 4), np.inf)
    out[:, 2:] = -np.inf
    np.minimum.at(out[:, 0], r, u0)
    np.minimum.at(out[:, 1], r, np.where(one_column, v0, 0))
    np.maximum.at(out[:, 2], r, u1 + 1)
    np.maximum.at(out[:, 3], r, np.where(one_column, v1, h - 1) + 1)
    out[~np.isfinite(out).all(axis=1)] = np.nan
    return out
