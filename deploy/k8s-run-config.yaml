# Run config for cm3d runs under CM3D_EXECUTOR=k8s (dagster-k8s's k8s_job_executor): one
# Kubernetes Job per step, in the code location's image. Model steps (2D detection and masks,
# training, teacher predictions) add a GPU node selector, toleration and nvidia.com/gpu through
# their `dagster-k8s/config` tag (assets/placement.py); every other step gets step_k8s_config.
# Use as the run config of the jobs (Launchpad, sensor/schedule run_config) or via
# `dagster job launch -c deploy/k8s-run-config.yaml`; tests/deploy/test_k8s_config.py validates it.
execution:
  config:
    job_namespace: cm3d
    max_concurrent: 16          # steps of one run in flight at once
    image_pull_policy: IfNotPresent
    env_secrets:
      - cm3d-postgres           # CM3D_PG_HOST, CM3D_PG_PORT, CM3D_PG_USER, CM3D_PG_PASSWORD, CM3D_PG_DB
      - cm3d-object-store       # AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_ENDPOINT_URL, AWS_DEFAULT_REGION
    env_vars:
      - CM3D_HOME=/data/cm3d    # checkpoints of the training stages (a shared volume)
    step_k8s_config:            # CPU steps: lifting, NMS, BEV, fusion, evaluation, exports
      container_config:
        resources:
          requests: {cpu: "2", memory: 8Gi}
          limits: {memory: 16Gi}
      pod_spec_config:
        node_selector: {cm3d/pool: cpu}
loggers:
  console:
    config:
      log_level: INFO
