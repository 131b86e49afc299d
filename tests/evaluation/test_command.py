"""`cm3d eval` end to end on JSON files in tmp_path, including every error path."""

from __future__ import annotations

import argparse
import io
import json

import pytest

from cm3d_pipeline.errors import Cm3dError
from cm3d_pipeline.commands import evaluate as command
from cm3d_pipeline.evaluation.synthetic import SyntheticOptions, synthetic_case


def _run(*argv: str) -> str:
    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    out = io.StringIO()
    assert command.run(parser.parse_args(list(argv)), stream=out) == 0
    return out.getvalue()


@pytest.fixture()
def files(tmp_path):
    case = synthetic_case(4, SyntheticOptions(num_samples=12, with_bike_racks=False))
    gt, pred = tmp_path / "gt.json", tmp_path / "pred.json"
    gt.write_text(json.dumps(case.gt_doc))
    pred.write_text(json.dumps(case.pred_doc))
    return gt, pred, case


def test_nuscenes_protocol_prints_and_writes_metrics(files, tmp_path):
    gt, pred, _ = files
    out_path = tmp_path / "out" / "metrics.json"
    text = _run("--gt", str(gt), "--pred", str(pred), "--out", str(out_path))
    metrics = json.loads(out_path.read_text())
    for key in ("mAP", "NDS", "mATE", "mASE", "mAOE", "mAVE", "mAAE", "per_class_AP"):
        assert key in metrics
    assert set(metrics["per_class_AP"]["car"]) == {"0.5", "1.0", "2.0", "4.0"}
    assert metrics["per_class_tp_errors"]["traffic_cone"]["orient_err"] is None  # NaN -> null
    assert f"NDS:  {metrics['NDS']:6.4f}" in text and "traffic_cone" in text
    assert [p.name for p in out_path.parent.iterdir()] == ["metrics.json"]  # no temp file left


def test_other_protocols(files, tmp_path):
    gt, pred, _ = files
    out_path = tmp_path / "agnostic.json"
    _run("--gt", str(gt), "--pred", str(pred), "--protocol", "class-agnostic", "--out", str(out_path))
    assert list(json.loads(out_path.read_text())["per_class_AP"]) == ["object"]
    text = _run("--gt", str(gt), "--pred", str(pred), "--protocol", "waymo", "--max-range", "30",
                "--out", str(out_path))
    waymo = json.loads(out_path.read_text())
    assert "mAPH" in waymo and waymo["max_range"] == 30.0 and "traffic_cone" not in waymo["per_class_AP"]
    assert "range cap: 30 m" in text


def test_missing_and_unknown_samples(files, tmp_path):
    gt, pred, case = files
    doc = json.loads(pred.read_text())
    dropped = sorted(doc["results"])[:2]
    for token in dropped:
        del doc["results"][token]
    partial = tmp_path / "partial.json"
    partial.write_text(json.dumps(doc))
    with pytest.raises(Cm3dError, match=rf"2 ground-truth sample\(s\) are missing .*{dropped[0]!r}"):
        _run("--gt", str(gt), "--pred", str(partial))
    out_path = tmp_path / "m.json"
    text = _run("--gt", str(gt), "--pred", str(partial), "--allow-missing-samples", "--out", str(out_path))
    assert "2 ground-truth samples had no predictions" in text
    result = json.loads(out_path.read_text())
    assert sorted(result["missing_samples"]) == dropped and result["num_samples"] == 10
    doc["results"]["not-a-sample"] = []
    partial.write_text(json.dumps(doc))
    with pytest.raises(Cm3dError, match=r"not in the ground truth: 'not-a-sample'"):
        _run("--gt", str(gt), "--pred", str(partial), "--allow-missing-samples")


def test_input_errors_name_the_file(files, tmp_path):
    gt, pred, _ = files
    doc = json.loads(pred.read_text())
    token = next(t for t, boxes in doc["results"].items() if len(boxes) > 1)
    doc["results"][token][1]["detection_name"] = "van"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    expected = rf"file .*bad.json, sample {token!r}, box 1, field 'detection_name': unknown class"
    with pytest.raises(Cm3dError, match=expected):
        _run("--gt", str(gt), "--pred", str(bad))
    doc["results"][token] = [doc["results"][token][0]] * 501
    bad.write_text(json.dumps(doc))
    with pytest.raises(Cm3dError, match=r"501 predicted boxes, but only <= 500"):
        _run("--gt", str(gt), "--pred", str(bad))
    with pytest.raises(Cm3dError, match="--max-range must be > 0"):
        _run("--gt", str(gt), "--pred", str(pred), "--max-range", "0")


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("size", [1.0, 2.0], "expected 3 numbers, got 2"),
        ("translation", [1.0, float("nan"), 0.0], "values must be finite"),
        ("rotation", [1.0, 0.0, 0.0], "expected 4 numbers, got 3"),
        ("attribute_name", "vehicle.flying", "unknown attribute"),
        ("detection_score", None, "must be a finite number"),
    ],
)
def test_each_box_error_reaches_the_cli(files, tmp_path, field, value, message):
    gt, pred, _ = files
    doc = json.loads(pred.read_text())
    token = next(t for t, boxes in doc["results"].items() if boxes)
    doc["results"][token][0][field] = value
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))  # NaN is written as a bare NaN literal, which json.load accepts
    with pytest.raises(Cm3dError, match=rf"file .*bad.json, sample {token!r}, box 0, field {field!r}: {message}"):
        _run("--gt", str(gt), "--pred", str(bad))


def test_malformed_json_reaches_the_cli(files, tmp_path):
    gt, _, _ = files
    bad = tmp_path / "bad.json"
    bad.write_text('{"results": {"a": [1, 2,]}}')
    with pytest.raises(Cm3dError, match=r"bad.json: not valid JSON: Expecting value at line 1 column 25"):
        _run("--gt", str(gt), "--pred", str(bad))
    with pytest.raises(Cm3dError, match=r"bad.json, field 'ego_translation': ground truth needs"):
        doc = json.loads(gt.read_text())
        del doc["ego_translation"]
        bad.write_text(json.dumps(doc))
        _run("--gt", str(bad), "--pred", str(bad))


def test_through_the_cm3d_entry_point(files, capsys):
    cli = pytest.importorskip("cm3d_pipeline.commands.cli")
    try:
        cli.build_parser()
    except ImportError as exc:  # another subcommand's module is not there yet
        pytest.skip(f"cm3d CLI not importable: {exc}")
    gt, pred, _ = files
    assert cli.main(["eval", "--gt", str(gt), "--pred", str(pred)]) == 0
    assert "NDS" in capsys.readouterr().out
    assert cli.main(["eval", "--gt", str(gt), "--pred", str(gt.parent / "nope.json")]) == 2
    assert "file not found" in capsys.readouterr().err


def test_no_evaluable_ground_truth_is_said_with_the_reason(files, tmp_path):
    gt, pred, _ = files
    doc = json.loads(gt.read_text())
    for boxes in doc["results"].values():
        for box in boxes:  # every box 200 m east of its ego: beyond every class range (<= 50 m)
            box["translation"][0] = box["ego_translation"][0] + 200.0
    far = tmp_path / "far_gt.json"
    far.write_text(json.dumps(doc))
    text = _run("--gt", str(far), "--pred", str(pred))
    total = sum(len(b) for b in doc["results"].values())
    assert f"NOTE: no ground-truth box is evaluable: of its {total} boxes, {total} beyond the class ranges" in text
    assert "every AP below is 0 by definition" in text and "mAP:  0.0000" in text
    assert "NOTE" not in _run("--gt", str(gt), "--pred", str(pred))


def test_a_closed_pipe_ends_the_command_quietly(files):
    import subprocess
    import sys

    gt, pred, _ = files
    proc = subprocess.Popen([sys.executable, "-m", "cm3d_pipeline.commands.cli", "eval", "--gt", str(gt), "--pred", str(pred)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader is gone before the first line (as `| head -0`)
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 1
    assert "Traceback" not in err and "BrokenPipeError" not in err and "Exception ignored" not in err, err
