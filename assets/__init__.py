"""Dagster asset definitions of cm3d, one module per stage group; thin wrappers over cm3d_pipeline."""
