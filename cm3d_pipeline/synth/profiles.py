"""Per-class and per-material appearance tables of the synthetic world (sizes, colours, LiDAR intensity).

Sizes are the nuScenes dataset means of METHOD.md section 2 (paper appendix), stored here as
[w, l, h] like the paper table and converted to (length, width, height) by `mean_lwh_m`. They
live beside the generator rather than in `cm3d_pipeline/data/` because they describe the
synthetic world, not a labeling prior; the labeling stages must not import them (a pipeline
that read its shape prior from the generator's table would be graded on its own answer).

Colours are BGR (OpenCV order), 0-255. Intensities are on the nuScenes 0-255 scale.
"""

from __future__ import annotations

from dataclasses import dataclass

BGR = tuple[int, int, int]


@dataclass(frozen=True)
class ClassProfile:
    """How objects of one class look and move.

    Attributes:
        name: one of the 10 detection classes.
        mean_wlh_m: dataset-mean size [width, length, height] in metres.
        colours_bgr: palette the object's body colour is drawn from (then jittered).
        intensity: mean LiDAR return intensity of the object's surface (0-255).
        speed_range_mps: (min, max) speed of a moving object of this class, m/s.
        rider_height_m: (with rider, without rider) height offsets for cycles, metres; the
            nuScenes cycle box includes the rider, so ridden cycles are taller than parked ones.
    """

    name: str
    mean_wlh_m: tuple[float, float, float]
    colours_bgr: tuple[BGR, ...]
    intensity: float
    speed_range_mps: tuple[float, float] = (0.0, 0.0)
    rider_height_m: tuple[float, float] = (0.0, 0.0)

    @property
    def mean_lwh_m(self) -> tuple[float, float, float]:
        """Mean size as (length, width, height), the box convention of `cm3d_pipeline.boxes`."""
        w, l, h = self.mean_wlh_m
        return (l, w, h)


_CAR_PAINT: tuple[BGR, ...] = (
    (235, 235, 235), (40, 40, 40), (170, 170, 165), (40, 40, 190), (150, 80, 30),
    (110, 110, 105), (60, 120, 60), (200, 190, 170),
)

# one entry per detection class, in `cm3d_pipeline.classes.CLASSES` order (tests/synth checks it)
CLASS_PROFILES: dict[str, ClassProfile] = {
    p.name: p
    for p in (
        ClassProfile("car", (1.91, 4.62, 1.68), _CAR_PAINT, 28.0, (5.0, 12.0)),
        ClassProfile("truck", (2.38, 6.89, 2.60), ((230, 230, 230), (40, 120, 220), (160, 90, 40)), 32.0, (5.0, 10.0)),
        ClassProfile("bus", (2.59, 11.47, 3.81), ((40, 40, 200), (30, 200, 230), (230, 230, 230)), 34.0, (4.0, 9.0)),
        ClassProfile("trailer", (2.29, 10.20, 3.70), ((225, 225, 225), (150, 150, 150)), 30.0, (5.0, 9.0)),
        ClassProfile("construction_vehicle", (2.47, 5.5, 2.38), ((20, 180, 240), (20, 120, 240)), 36.0),
        ClassProfile("pedestrian", (0.60, 0.73, 1.76), ((60, 50, 40), (30, 30, 30), (150, 60, 60), (60, 60, 160), (190, 190, 190)),
                     14.0, (0.8, 1.7)),
        ClassProfile("motorcycle", (0.76, 1.95, 1.57), ((30, 30, 30), (40, 40, 200), (190, 120, 40)), 26.0, (6.0, 12.0),
                     (0.15, -0.30)),
        ClassProfile("bicycle", (0.63, 1.82, 1.39), ((30, 30, 30), (40, 160, 40), (180, 60, 60), (60, 60, 200)), 18.0, (3.0, 6.5),
                     (0.30, -0.30)),
        ClassProfile("traffic_cone", (0.42, 0.43, 0.70), ((20, 110, 250),), 110.0),
        ClassProfile("barrier", (0.60, 2.32, 1.06), ((40, 40, 210), (30, 190, 240), (230, 230, 230)), 70.0),
    )
}


@dataclass(frozen=True)
class MaterialProfile:
    """Appearance of an unlabelled surface (ground materials, buildings, poles, the ego body)."""

    name: str
    colour_bgr: BGR
    intensity: float


GROUND_MATERIALS: tuple[MaterialProfile, ...] = (
    MaterialProfile("terrain", (70, 120, 95), 9.0),
    MaterialProfile("asphalt", (85, 85, 88), 6.0),
    MaterialProfile("sidewalk", (160, 165, 168), 16.0),
    MaterialProfile("marking", (235, 235, 235), 60.0),
    MaterialProfile("marking_yellow", (40, 200, 230), 55.0),
)
"""Ground materials, indexed by the material raster value of `cm3d_pipeline.synth.ground`."""

BUILDING = MaterialProfile("building", (150, 160, 175), 22.0)
POLE = MaterialProfile("pole", (110, 110, 110), 40.0)
EGO_BODY = MaterialProfile("ego_body", (200, 200, 200), 25.0)
