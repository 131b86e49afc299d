"""The Dagster code location, at the module path users, workspace.yaml and deploy configs name.

`dagster dev` / `dagster asset materialize -m cm3d_pipeline.definitions` load `defs` from here,
built when Dagster loads the location (environment and $CM3D_HOME/resources.json read then) by
`cm3d_pipeline.orchestration.definitions.code_location`. This module is part
of the orchestration layer (pyproject's import-linter contracts), not of the Dagster-free library.
"""

from cm3d_pipeline.orchestration.definitions import code_location

defs = code_location()
