"""The fault-injection soak's small version (the full one: `python -m tests.soak.fault_soak`, docs/pipeline.md).

12 logs, one of each fault kind and 4 good ones, one keyframe each: every good log and the
finished growing copy are labeled, every fault is reported once with the outcome its kind must
get, a `kill -9` mid-run and two concurrent runs of one scene lose nothing and leave no
temporary file.
"""

from __future__ import annotations

from pathlib import Path

from tests.soak.fault_soak import EXPECTED, expected_outcome, run_soak
import pytest

pytestmark = pytest.mark.slow  # whole DAG runs or subprocesses (pyproject: markers)


def test_damaged_logs_are_reported_once_and_good_ones_survive_kills_and_races(tmp_path: Path) -> None:
    report = run_soak(tmp_path / "soak", scenes=12, keyframes=1, distinct=3, log=lambda line: None)
    assert report["faults"] == {kind: 1 for kind in EXPECTED}
    outcomes = {o["kind"]: (o["outcome"], o["reports"]) for o in report["outcomes"].values()}
    # one keyframe per scene: a damaged keyframe is the whole scene, so its run fails
    # (tests/pipeline/test_frame_failures.py has a keyframe failing alone among three)
    assert outcomes == {kind: (expected_outcome(kind, 1), 1) for kind in EXPECTED}, report["outcomes"]
    why = {o["kind"]: o["why"] for o in report["outcomes"].values()}
    assert "NaN" in why["nan_points"] and "cannot be decoded" in why["corrupt_jpeg"]
    assert report["scenes_labeled"] == report["scenes_expected_labeled"] == 5
    assert report["reports_on_the_quiet_tick"] == 0
    assert report["kill"]["killed_mid_run"] and report["concurrent"]["exit_codes"] == [0, 0]
    assert report["good_outputs_lost"] == 0, report["problems"]
    assert report["partial_files"] == 0, report["partials"]
