"""Dagster orchestration: the code location's definitions, local runs of the DAG, quiet Dagster output.

Above `assets` / `resources` and below `cm3d_pipeline.commands`; the library under it never
imports Dagster (pyproject's import-linter contracts).
"""
