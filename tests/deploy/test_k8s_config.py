"""The code location under CM3D_EXECUTOR=k8s: deploy/k8s-run-config.yaml validates against every
job, and dagster-k8s builds model steps' pods on GPU nodes with a GPU, other steps' without.
No cluster is needed (none is available here)."""

from __future__ import annotations

import json

import dagster as dg
import pytest
import yaml

from tests.conftest import REPO_ROOT

dagster_k8s_job = pytest.importorskip("dagster_k8s.job", reason="the k8s extra is not installed: pip install -e '.[k8s]'")

RUN_CONFIG = yaml.safe_load((REPO_ROOT / "deploy" / "k8s-run-config.yaml").read_text())
MODEL_STEPS = {"camera_detections", "camera_masks"}


@pytest.fixture(scope="module")
def k8s_defs() -> dg.Definitions:
    from cm3d_pipeline.orchestration import definitions as d

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("CM3D_EXECUTOR", "k8s")
        return d.build_definitions()


def test_every_job_runs_on_the_k8s_executor_and_accepts_the_documented_run_config(k8s_defs: dg.Definitions) -> None:
    jobs = [job for job in k8s_defs.resolve_all_job_defs() if not job.name.startswith("__")]
    assert {"ingest_job", "frames_job", "scene_rollup_job", "summary_job", "training_job"} <= {j.name for j in jobs}
    for job in jobs:
        assert job.executor_def.name == "k8s", job.name
        dg.validate_run_config(job, RUN_CONFIG)


def test_a_misspelt_run_config_field_is_refused(k8s_defs: dg.Definitions) -> None:
    bad = json.loads(json.dumps(RUN_CONFIG))
    step = bad["execution"]["config"]["step_k8s_config"]
    step["container_confg"] = step.pop("container_config")
    with pytest.raises(dg.DagsterInvalidConfigError, match="container_confg"):
        dg.validate_run_config(k8s_defs.resolve_job_def("frames_job"), bad)


def _pod(user_config) -> object:
    job = dagster_k8s_job.construct_dagster_k8s_job(
        dagster_k8s_job.DagsterK8sJobConfig(job_image="registry.example.com/perception/cm3d:0.1.0",
                                            dagster_home="/opt/dagster/dagster_home"),
        args=["dagster", "api", "execute_step"], job_name="cm3d-step", user_defined_k8s_config=user_config,
        component="step_worker")
    return job.spec.template.spec


def test_model_steps_get_a_gpu_node_and_a_gpu_and_other_steps_the_cpu_pool(k8s_defs: dg.Definitions) -> None:
    frames = k8s_defs.resolve_job_def("frames_job")
    step_default = dagster_k8s_job.UserDefinedDagsterK8sConfig.from_dict(RUN_CONFIG["execution"]["config"]["step_k8s_config"])
    seen = set()
    for node in frames.graph.nodes:
        tags = dict(node.definition.tags)
        if node.name in MODEL_STEPS:
            seen.add(node.name)
            assert node.definition.pool == "gpu"
            spec = _pod(dagster_k8s_job.get_user_defined_k8s_config(tags))
            assert spec.node_selector == {"nvidia.com/gpu.present": "true"}
            assert spec.containers[0].resources.limits["nvidia.com/gpu"] == "1"
            assert any(t.key == "nvidia.com/gpu" for t in spec.tolerations)
        else:
            assert "dagster-k8s/config" not in tags, node.name
            spec = _pod(step_default)
            assert spec.node_selector == {"cm3d/pool": "cpu"}
            assert "nvidia.com/gpu" not in (spec.containers[0].resources.limits or {})
    assert seen == MODEL_STEPS


def test_the_gpu_step_config_can_be_replaced_and_a_bad_one_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    from assets import placement
    from cm3d_pipeline.errors import Cm3dError

    custom = {"pod_spec_config": {"node_selector": {"cloud.google.com/gke-accelerator": "nvidia-h100-80gb"}}}
    monkeypatch.setenv(placement.GPU_STEP_CONFIG_ENV, json.dumps(custom))
    assert placement.gpu_step_config() == custom
    spec = _pod(dagster_k8s_job.get_user_defined_k8s_config({placement.K8S_CONFIG_TAG: json.dumps(custom)}))
    assert spec.node_selector == {"cloud.google.com/gke-accelerator": "nvidia-h100-80gb"}
    monkeypatch.setenv(placement.GPU_STEP_CONFIG_ENV, "[1, 2]")
    with pytest.raises(Cm3dError, match="must be a JSON object"):
        placement.gpu_step_config()


def test_an_unknown_executor_is_refused_naming_the_choices(monkeypatch: pytest.MonkeyPatch) -> None:
    from cm3d_pipeline.orchestration import definitions as d

    monkeypatch.setenv("CM3D_EXECUTOR", "celery")
    with pytest.raises(ValueError, match="choose multiprocess, in_process or k8s"):
        d.build_executor()
    assert d.build_executor("multiprocess").name == "cm3d_multiprocess"


def test_the_default_executor_forks_steps_from_a_preloaded_server_and_honours_run_config(monkeypatch: pytest.MonkeyPatch) -> None:
    from cm3d_pipeline.orchestration import definitions as d

    monkeypatch.delenv("CM3D_EXECUTOR", raising=False)
    monkeypatch.setenv("CM3D_MAX_CONCURRENT_STEPS", "3")
    job = d.build_definitions().resolve_job_def("frames_job")
    default = dg.validate_run_config(job, {})["execution"]["cm3d_multiprocess"]["multiprocess"]
    assert default["start_method"] == {"forkserver": {"preload_modules": ["cm3d_pipeline.definitions"]}}
    assert default["max_concurrent"] == 3
    chosen = dg.validate_run_config(job, {"execution": {"config": {"in_process": {}}}})["execution"]["cm3d_multiprocess"]
    assert list(chosen) == ["in_process"]  # docs/pipeline.md: one process per run
    spawn = dg.validate_run_config(job, {"execution": {"config": {"multiprocess": {"start_method": {"spawn": {}}, "max_concurrent": 1}}}})
    assert spawn["execution"]["cm3d_multiprocess"]["multiprocess"]["start_method"] == {"spawn": {}}
