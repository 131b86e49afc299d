"""Each per-frame stage's code_version changes whenever its output changes (what relabel_schedule relies on).

The stages run on a fixed seeded synthetic scene; each output's digest (floats rounded to 1e-3,
so that summation order does not matter) is pinned with the stage's code version in
stage_golden.json. A changed output under the same code version fails: bump the stage's
`code_version`, then refresh the file with `CM3D_UPDATE_GOLDEN=1 pytest tests/pipeline/test_stage_versions.py`.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import dagster as dg
import numpy as np
import pyarrow as pa

from cm3d_pipeline.orchestration import definitions as d
from cm3d_pipeline.labelstore import LabelStore
from cm3d_pipeline.orchestration.local_runs import run_scenes
from cm3d_pipeline.synth import SynthConfig, generate_scene
from resources.models import Detector2D, Segmenter

GOLDEN = Path(__file__).with_name("stage_golden.json")
SCENE = "synth-golden"


def _digest_value(h: "hashlib._Hash", value: object) -> None:
    if isinstance(value, pa.Table):
        for name in value.column_names:
            column = value.column(name)
            h.update(name.encode())
            if pa.types.is_floating(column.type):
                h.update(np.round(column.to_numpy(zero_copy_only=False).astype(np.float64), 3).tobytes())
            else:
                h.update(json.dumps(column.to_pylist(), default=str).encode())
    elif isinstance(value, np.ndarray):
        h.update(np.round(value.astype(np.float64), 3).tobytes())
    else:
        h.update(json.dumps(value, sort_keys=True, default=str).encode())


def _stage_digests(tmp_path: Path) -> dict[str, str]:
    logs, labels = tmp_path / "logs", tmp_path / "labels"
    generate_scene(logs / f"{SCENE}.mcap", SynthConfig().with_overrides(num_keyframes=2, image_width=320, image_height=180),
                   seed=7, name=SCENE)
    models = {"detector": Detector2D(backend="oracle", oracle_noise=0.05, oracle_miss_rate=0.1),
              "segmenter": Segmenter(backend="grabcut", grabcut_crop_px=64)}
    with dg.instance_for_test() as instance:
        run_scenes(instance, logs, labels, resources=models, log_level="WARNING")
    store = LabelStore(labels)
    out = {}
    for asset in d.FRAME_ASSETS:
        name = asset.key.path[-1]
        h = hashlib.sha256()
        for frame, value in store.iter_frames(name, SCENE):
            h.update(frame.encode())
            _digest_value(h, value)
        out[name] = h.hexdigest()[:16]
    return out


def test_a_changed_stage_output_comes_with_a_new_code_version(tmp_path: Path) -> None:
    digests = _stage_digests(tmp_path)
    versions = {a.key.path[-1]: a.code_versions_by_key[a.key] for a in d.FRAME_ASSETS}
    current = {name: {"code_version": versions[name], "digest": digests[name]} for name in digests}
    if os.environ.get("CM3D_UPDATE_GOLDEN"):
        GOLDEN.write_text(json.dumps(current, indent=1, sort_keys=True) + "\n")
    golden = json.loads(GOLDEN.read_text())
    assert set(golden) == set(current), "stage_golden.json lists other stages: refresh it (CM3D_UPDATE_GOLDEN=1)"
    problems = []
    for name, now in sorted(current.items()):
        was = golden[name]
        if now["code_version"] == was["code_version"] and now["digest"] != was["digest"]:
            problems.append(f"{name}: its output changed but its code_version is still {now['code_version']!r}: bump it")
        elif now["code_version"] != was["code_version"] and now["digest"] == was["digest"] is not None:
            problems.append(f"{name}: code_version {was['code_version']!r} -> {now['code_version']!r} with the same output: "
                            "refresh stage_golden.json (CM3D_UPDATE_GOLDEN=1) if the bump is meant")
        elif now["code_version"] != was["code_version"]:
            problems.append(f"{name}: new code_version {now['code_version']!r}: refresh stage_golden.json (CM3D_UPDATE_GOLDEN=1)")
    assert not problems, "\n".join(problems)
