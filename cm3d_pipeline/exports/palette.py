"""The fixed colours of pseudo-label boxes in the Foxglove export, one per detection class.

The colours are those of the nuScenes devkit's colour map (`nuscenes/utils/color_map.py`) for
the category each detection class comes from, so exports look like the devkit's renders.
Classes outside the ten (e.g. the LiDAR-only "object") are light grey.
"""

from __future__ import annotations

from cm3d_pipeline.classes import CLASSES

# RGB, 0-255.
CLASS_COLOURS_RGB: dict[str, tuple[int, int, int]] = {
    "car": (255, 158, 0),  # orange
    "truck": (255, 99, 71),  # tomato
    "bus": (255, 69, 0),  # orangered
    "trailer": (255, 140, 0),  # darkorange
    "construction_vehicle": (233, 150, 70),  # darksalmon
    "pedestrian": (0, 0, 230),  # blue
    "motorcycle": (255, 61, 99),  # red
    "bicycle": (220, 20, 60),  # crimson
    "traffic_cone": (47, 79, 79),  # darkslategrey
    "barrier": (112, 128, 144),  # slategrey
}
OTHER_COLOUR_RGB: tuple[int, int, int] = (200, 200, 200)

if set(CLASS_COLOURS_RGB) != set(CLASSES):  # pragma: no cover - guards edits of either table
    raise RuntimeError("CLASS_COLOURS_RGB must name exactly the 10 detection classes")


def class_colour(name: str, alpha: float = 0.5) -> tuple[float, float, float, float]:
    """RGBA in [0, 1] of a class (OTHER_COLOUR_RGB for names outside the 10 classes)."""
    r, g, b = CLASS_COLOURS_RGB.get(name, OTHER_COLOUR_RGB)
    return r / 255.0, g / 255.0, b / 255.0, float(alpha)
