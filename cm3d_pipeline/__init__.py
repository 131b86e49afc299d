"""cm3d: shelf-supervised 3D pseudo-labels from MCAP drives (library; never imports dagster)."""

__version__ = "0.1.0"
