"""Per-scene exports of pseudo-labels: a Foxglove MCAP overlay and nuScenes results JSON (docs/exports.md)."""
