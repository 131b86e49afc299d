"""The `cm3d` command line: `cli.main` and one module per subcommand (docs/cli.md).

The top layer: commands may import the orchestration layer (`cm3d_pipeline.orchestration`),
`assets`, `resources` and the library; nothing imports them (pyproject's import-linter contracts).
"""
