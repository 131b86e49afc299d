"""Where model steps run: the "gpu" concurrency pool and, under the k8s executor, GPU nodes.

Every model step (2D detection and segmentation, training, teacher predictions) joins GPU_POOL;
the instance caps how many run at once across all runs (deploy/dagster.yaml, or
`dagster instance concurrency set gpu N`). GPU_OP_TAGS is the `dagster-k8s/config` tag of those
steps: a GPU node selector, the GPU taint's toleration and one `nvidia.com/gpu`, which
dagster-k8s's k8s_job_executor applies to each step's pod (other executors ignore it).
$CM3D_K8S_GPU_STEP_CONFIG, a JSON object of the same shape, replaces it (read when the code
location loads).
"""

import json
import os

from cm3d_pipeline.errors import Cm3dError

GPU_POOL = "gpu"
K8S_CONFIG_TAG = "dagster-k8s/config"
GPU_STEP_CONFIG_ENV = "CM3D_K8S_GPU_STEP_CONFIG"

DEFAULT_GPU_STEP_CONFIG = {
    "container_config": {
        "resources": {
            "requests": {"cpu": "4", "memory": "24Gi", "nvidia.com/gpu": "1"},
            "limits": {"memory": "48Gi", "nvidia.com/gpu": "1"},
        },
    },
    "pod_spec_config": {
        "node_selector": {"nvidia.com/gpu.present": "true"},
        "tolerations": [{"key": "nvidia.com/gpu", "operator": "Exists", "effect": "NoSchedule"}],
    },
}


def gpu_step_config() -> dict:
    """The k8s step config of model steps: $CM3D_K8S_GPU_STEP_CONFIG when set, else DEFAULT_GPU_STEP_CONFIG."""
    text = os.environ.get(GPU_STEP_CONFIG_ENV, "").strip()
    if not text:
        return DEFAULT_GPU_STEP_CONFIG
    try:
        config = json.loads(text)
    except ValueError as exc:
        raise Cm3dError(f"${GPU_STEP_CONFIG_ENV} is not JSON: {exc}") from exc
    if not isinstance(config, dict):
        raise Cm3dError(f"${GPU_STEP_CONFIG_ENV} must be a JSON object (container_config, pod_spec_config, ...)")
    return config


GPU_OP_TAGS = {K8S_CONFIG_TAG: json.dumps(gpu_step_config(), sort_keys=True)}
