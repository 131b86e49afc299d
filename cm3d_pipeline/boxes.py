"""The one internal box convention and its Arrow schema.

Convention (METHOD.md section 5): centre (x, y, z) in a named frame (global unless said otherwise),
`length` along the heading, `width` across it, `height` along +z, `yaw` about +z from +x in
radians. nuScenes [w, l, h] sizes and scalar-first quaternions exist only at the edges.

Barriers: inside cm3d a barrier's length is its long side (as the shape priors and the
synthetic world have it, and as a lane heading gives it); nuScenes annotates barriers the other
way round (heading across the barrier: length ~0.5 m, width ~2 m). `barriers_from_nuscenes` and
`barriers_to_nuscenes` convert at the nuScenes edges (importers, results JSON); the box itself is
the same. Barrier orientation is scored modulo pi, so the quarter turn is exact both ways.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from cm3d_pipeline.classes import AGNOSTIC_CLASS
from cm3d_pipeline.geometry import wrap_angle

BOX_SCHEMA = pa.schema(
    [
        ("scene", pa.string()),
        ("frame", pa.int32()),
        ("timestamp", pa.int64()),  # keyframe LiDAR timestamp, ns
        ("class", pa.string()),
        ("score", pa.float64()),
        ("x", pa.float64()),
        ("y", pa.float64()),
        ("z", pa.float64()),
        ("length", pa.float64()),
        ("width", pa.float64()),
        ("height", pa.float64()),
        ("yaw", pa.float64()),
        ("vx", pa.float64()),
        ("vy", pa.float64()),
        ("source", pa.string()),
        ("track_id", pa.string()),
        ("heading_source", pa.string()),
        ("num_points", pa.int64()),
        ("attribute", pa.string()),  # nuScenes attribute name, "" when none
    ]
)


BARRIER = "barrier"


def barriers_from_nuscenes(classes: list[str] | NDArray, length: NDArray, width: NDArray, yaw: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """(length, width, yaw) with nuScenes-style barriers (length < width) turned to cm3d's (length >= width).

    The same rectangle: length and width swap and the yaw turns by -pi/2. Other boxes are unchanged.
    """
    return _turn_barriers(classes, length, width, yaw, nuscenes_way=True)


def barriers_to_nuscenes(classes: list[str] | NDArray, length: NDArray, width: NDArray, yaw: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """Inverse of barriers_from_nuscenes: barriers with length > width written the nuScenes way round."""
    return _turn_barriers(classes, length, width, yaw, nuscenes_way=False)


def _turn_barriers(classes: list[str] | NDArray, length: NDArray, width: NDArray, yaw: NDArray, *,
                   nuscenes_way: bool) -> tuple[NDArray, NDArray, NDArray]:
    """Copies of (length, width, yaw) with the barriers that are the given way round turned a quarter
    (nuscenes_way: those with length < width, turned by -pi/2; else those with length > width, by +pi/2)."""
    length, width, yaw = (np.array(a, dtype=np.float64, copy=True).reshape(-1) for a in (length, width, yaw))
    if not len(length):
        return length, width, yaw
    turn = (np.asarray(classes, dtype=object) == BARRIER) & ((length < width) if nuscenes_way else (length > width))
    length[turn], width[turn] = width[turn].copy(), length[turn].copy()
    yaw[turn] = wrap_angle(yaw[turn] + (-np.pi / 2 if nuscenes_way else np.pi / 2))
    return length, width, yaw


def with_columns(boxes: pa.Table, columns: dict[str, object]) -> pa.Table:
    """The table with the named columns replaced by `columns` values, each kept at its schema type."""
    for name, values in columns.items():
        index = boxes.schema.get_field_index(name)
        boxes = boxes.set_column(index, name, pa.array(values, boxes.schema.field(index).type))
    return boxes


def empty_boxes() -> pa.Table:
    """A zero-row table with BOX_SCHEMA."""
    return BOX_SCHEMA.empty_table()


def boxes_table(columns: dict[str, object]) -> pa.Table:
    """Build a BOX_SCHEMA table from column arrays; missing optional columns get defaults.

    Raises:
        ValueError: a required geometric column is missing or a column has the wrong length.
    """
    required = ("x", "y", "z", "length", "width", "height", "yaw")
    missing = [name for name in required if name not in columns]
    if missing:
        raise ValueError(f"box columns missing: {', '.join(missing)}")
    n = len(np.asarray(columns["x"]))
    defaults: dict[str, object] = {
        "scene": "", "frame": -1, "timestamp": 0, "class": "", "score": 1.0, "vx": 0.0,
        "vy": 0.0, "source": "", "track_id": "", "heading_source": "", "num_points": -1,
        "attribute": "",
    }
    arrays = []
    for field in BOX_SCHEMA:
        value = columns.get(field.name, defaults.get(field.name))
        if np.isscalar(value) or value is None:
            value = [value] * n
        value = list(value) if not isinstance(value, np.ndarray) else value
        if len(value) != n:
            raise ValueError(f"box column {field.name!r} has {len(value)} rows, expected {n}")
        arrays.append(pa.array(value, type=field.type))
    return pa.Table.from_arrays(arrays, schema=BOX_SCHEMA)


def classified(boxes: pa.Table) -> pa.Table:
    """The boxes that have a detection class: without the class-agnostic ("object") ones."""
    names = boxes.column("class").to_numpy(zero_copy_only=False)
    return boxes.filter(pa.array(names != AGNOSTIC_CLASS)) if (names == AGNOSTIC_CLASS).any() else boxes


def as_class_agnostic(boxes: pa.Table) -> pa.Table:
    """Every box relabelled to the class-agnostic class "object"."""
    index = boxes.schema.get_field_index("class")
    return boxes.set_column(index, "class", pa.array([AGNOSTIC_CLASS] * boxes.num_rows, boxes.schema.field(index).type))


def box_corners(center: NDArray, lwh: NDArray, yaw: NDArray) -> NDArray:
    """Corners of boxes, shape (B, 8, 3): bottom face first (counter-clockwise from front-left)."""
    center = np.asarray(center, dtype=np.float64).reshape(-1, 3)
    lwh = np.asarray(lwh, dtype=np.float64).reshape(-1, 3)
    yaw = np.asarray(yaw, dtype=np.float64).reshape(-1)
    sx = np.array([1, -1, -1, 1, 1, -1, -1, 1]) * 0.5
    sy = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * 0.5
    sz = np.array([-1, -1, -1, -1, 1, 1, 1, 1]) * 0.5
    local = np.stack([sx[None] * lwh[:, :1], sy[None] * lwh[:, 1:2], sz[None] * lwh[:, 2:3]], -1)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    return np.stack([x, y, local[..., 2]], -1) + center[:, None, :]


def points_in_boxes(
    points_xyz: NDArray, center: NDArray, lwh: NDArray, yaw: NDArray, *, max_pairs: int = 4_000_000
) -> NDArray:
    """Boolean mask (B, N): point n lies inside (or on the surface of) box b.

    Points and boxes must be in the same frame, boxes upright in it (yaw only). Work is chunked
    over boxes so temporaries stay near `max_pairs` box-point pairs whatever B and N are.
    """
    pts = np.asarray(points_xyz, dtype=np.float64)[:, :3]
    center = np.asarray(center, dtype=np.float64).reshape(-1, 3)
    lwh = np.asarray(lwh, dtype=np.float64).reshape(-1, 3)
    yaw = np.asarray(yaw, dtype=np.float64).reshape(-1)
    out = np.zeros((len(center), len(pts)), dtype=bool)
    if len(center) == 0 or len(pts) == 0:
        return out
    step = max(1, max_pairs // len(pts))
    for b0 in range(0, len(center), step):
        sl = slice(b0, b0 + step)
        dx = pts[None, :, 0] - center[sl, None, 0]
        dy = pts[None, :, 1] - center[sl, None, 1]
        c, s = np.cos(yaw[sl])[:, None], np.sin(yaw[sl])[:, None]
        half = lwh[sl] / 2
        inside = np.abs(c * dx + s * dy) <= half[:, None, 0]
        inside &= np.abs(-s * dx + c * dy) <= half[:, None, 1]
        inside &= np.abs(pts[None, :, 2] - center[sl, None, 2]) <= half[:, None, 2]
        out[sl] = inside
    return out
