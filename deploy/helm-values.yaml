# Values for the Dagster Helm chart (https://docs.dagster.io/deployment/oss/deployment-options/kubernetes),
# chart version matching dagster 1.13.27 (the version cm3d[postgres,k8s] pins):
#   helm repo add dagster https://dagster-io.github.io/helm
#   helm upgrade --install cm3d dagster/dagster --version 1.13.27 -n cm3d -f deploy/helm-values.yaml
# See docs/deploy.md for the image, secrets and the object-store layout.
global:
  postgresqlSecretName: cm3d-dagster-postgresql   # key postgresql-password

# The shared instance: an external PostgreSQL (managed or your own), not the chart's.
postgresql:
  enabled: false
  postgresqlHost: postgres.cm3d.svc.cluster.local
  postgresqlUsername: dagster
  postgresqlDatabase: dagster
  postgresqlParams: {}
  postgresqlScheme: postgresql+psycopg2          # SQLAlchemy 2.1: psycopg2, not psycopg 3
  service:
    port: 5432
generatePostgresqlPasswordSecret: false

# The cm3d code location: a gRPC server in the cm3d image (docs/deploy.md#image).
dagster-user-deployments:
  enabled: true
  deployments:
    - name: cm3d
      image:
        repository: registry.example.com/perception/cm3d
        tag: "0.1.0"                              # a unique tag per release: runs pin the image
        pullPolicy: IfNotPresent
      dagsterApiGrpcArgs: ["--module-name", "cm3d_pipeline.definitions"]
      port: 3030
      includeConfigInLaunchedRuns:
        enabled: true                             # run pods get the env and secrets below
      env:
        - name: CM3D_EXECUTOR                     # one Kubernetes Job per step (k8s_job_executor)
          value: k8s
        - name: CM3D_HOME                         # training checkpoints, resources.json
          value: /data/cm3d
        - name: CM3D_LOGS
          value: s3://drives/logs
        - name: CM3D_LABELS
          value: s3://drives/labels
        - name: CM3D_EXPORTS
          value: s3://drives/exports
        - name: CM3D_RELABEL_MAX_SCENES
          value: "200"
        - name: DAGSTER_EMIT_PARTITION_SUBSET_IN_PLANNED_EVENTS   # also set by the code location when it loads
          value: "1"
        - name: DAGSTER_EVENT_BATCH_SIZE                          # the run and step pods: one INSERT per step's batch
          value: "100"
      envSecrets:
        - name: cm3d-object-store                 # AWS_* incl. AWS_ENDPOINT_URL for MinIO/Ceph
      resources:
        requests: {cpu: 500m, memory: 2Gi}
      volumes:
        - name: cm3d-data
          persistentVolumeClaim: {claimName: cm3d-data}
      volumeMounts:
        - name: cm3d-data
          mountPath: /data/cm3d

# Each run is its own pod (the run worker); its steps are further pods under k8s_job_executor.
runLauncher:
  type: K8sRunLauncher
  config:
    k8sRunLauncher:
      envSecrets:
        - name: cm3d-object-store
      runK8sConfig:
        containerConfig:
          resources:
            requests: {cpu: "1", memory: 2Gi}
        podSpecConfig:
          nodeSelector: {cm3d/pool: cpu}

dagsterDaemon:
  enabled: true
  env:                                          # Dagster's bookkeeping switches where runs are created (cm3d_pipeline/orchestration/bookkeeping.py)
    - name: DAGSTER_EMIT_PARTITION_SUBSET_IN_PLANNED_EVENTS
      value: "1"
    - name: DAGSTER_EVENT_BATCH_SIZE
      value: "100"
  runCoordinator:
    enabled: true
    type: QueuedRunCoordinator
  runMonitoring:
    enabled: true
    startTimeoutSeconds: 600

# Scene runs in flight at once, and model steps in flight at once across all runs ("gpu" pool;
# set it to the number of GPUs, or `dagster instance concurrency set gpu N` later).
concurrency:
  runs:
    maxConcurrentRuns: 32
  pools:
    defaultLimit: 8
    granularity: op

dagsterWebserver:
  replicaCount: 1
  env:                                          # Dagster's bookkeeping switches where runs are created (cm3d_pipeline/orchestration/bookkeeping.py)
    - name: DAGSTER_EMIT_PARTITION_SUBSET_IN_PLANNED_EVENTS
      value: "1"
    - name: DAGSTER_EVENT_BATCH_SIZE
      value: "100"
