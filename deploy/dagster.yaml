# Dagster instance for a shared cm3d deployment: runs, event logs, schedules and sensor cursors in
# PostgreSQL, runs queued by the daemon, model steps limited through the "gpu" pool.
# Copy to $DAGSTER_HOME/dagster.yaml and set CM3D_PG_HOST, CM3D_PG_PORT, CM3D_PG_USER,
# CM3D_PG_PASSWORD and CM3D_PG_DB (docs/deploy.md). Needs: pip install 'cm3d[postgres]'.
storage:
  postgres:
    postgres_db:
      hostname: {env: CM3D_PG_HOST}
      port: {env: CM3D_PG_PORT}
      username: {env: CM3D_PG_USER}
      password: {env: CM3D_PG_PASSWORD}
      db_name: {env: CM3D_PG_DB}
      # SQLAlchemy 2.1 maps plain postgresql:// to psycopg 3; cm3d[postgres] installs psycopg2.
      scheme: postgresql+psycopg2

# Runs requested by sensors, schedules and the UI wait in a queue; the daemon starts at most
# max_concurrent_runs of them (one scene's frames run each), oldest first.
run_coordinator:
  module: dagster.core.run_coordinator
  class: QueuedRunCoordinator

concurrency:
  runs:
    max_concurrent_runs: 4
  pools:
    # Steps of the "gpu" pool (2D detection and segmentation, training, teacher predictions) that
    # may run at once across all runs; raise it to the number of GPUs, e.g.
    # `dagster instance concurrency set gpu 8`.
    default_limit: 1
    granularity: op

# A run whose process (or pod) died is marked failed instead of hanging in STARTED.
run_monitoring:
  enabled: true
  start_timeout_seconds: 600

telemetry:
  enabled: false
