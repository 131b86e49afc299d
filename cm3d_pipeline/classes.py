"""The 10 nuScenes detection classes and the per-class tables that depend only on the class."""

from __future__ import annotations

from typing import Literal

DetectionClass = Literal[
    "car", "truck", "bus", "trailer", "construction_vehicle",
    "pedestrian", "motorcycle", "bicycle", "traffic_cone", "barrier",
]

CLASSES: tuple[str, ...] = (
    "car", "truck", "bus", "trailer", "construction_vehicle",
    "pedestrian", "motorcycle", "bicycle", "traffic_cone", "barrier",
)

CLASS_INDEX: dict[str, int] = {name: i for i, name in enumerate(CLASSES)}

AGNOSTIC_CLASS = "object"
"""The class of boxes nothing classified (LiDAR-only boxes); scored by the class-agnostic protocol."""


def check_class(name: str, *, where: str) -> str:
    """Return `name` if it is one of the 10 classes, else raise naming `where` it came from."""
    from cm3d_pipeline.errors import Cm3dError

    if name not in CLASS_INDEX:
        raise Cm3dError(f"{where}: unknown class {name!r}; expected one of {', '.join(CLASSES)}")
    return name
