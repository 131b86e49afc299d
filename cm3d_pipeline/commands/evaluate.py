"""`cm3d eval`: evaluate nuScenes-format predictions against ground truth (docs/evaluation.md).

Prints a summary table and, with `--out`, writes the metrics JSON atomically. Errors are
`Cm3dError`s naming the file, sample, box and field; `cm3d` turns them into exit code 2.
"""

from __future__ import annotations

import argparse
import sys
from typing import TextIO


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the `cm3d eval` options on `parser`."""
    parser.add_argument("--gt", required=True, metavar="GT.json",
                        help="ground truth: results-format JSON with num_pts per box and top-level ego_translation")
    parser.add_argument("--pred", required=True, metavar="PRED.json", help="predictions in nuScenes results JSON")
    parser.add_argument("--protocol", choices=("nuscenes", "class-agnostic", "waymo"), default="nuscenes",
                        help="nuscenes (default, equals the devkit), class-agnostic (every box one class), "
                             "waymo (3D IoU matching, AP and APH)")
    parser.add_argument("--out", metavar="METRICS.json", help="write the metrics here (atomically)")
    parser.add_argument("--allow-missing-samples", action="store_true",
                        help="evaluate only the samples both files list instead of failing when the "
                             "predictions lack ground-truth samples")
    parser.add_argument("--max-range", type=float, metavar="M",
                        help="also drop boxes farther than M metres (xy) from the ego, e.g. 30")


def run(args: argparse.Namespace, *, stream: TextIO | None = None) -> int:
    """Run the evaluation described by parsed `args`; returns the exit code (0).

    Raises:
        Cm3dError: bad input files or options (the message names the file and field).
    """
    from cm3d_pipeline.evaluation.errors import EvaluationConfigError
    from cm3d_pipeline.evaluation.report import format_report
    from cm3d_pipeline.evaluation.results_json import write_json_atomic
    from cm3d_pipeline.evaluation.runner import evaluate_files

    if args.max_range is not None and not args.max_range > 0:
        raise EvaluationConfigError(f"--max-range must be > 0, got {args.max_range}")
    report = evaluate_files(
        args.gt, args.pred, protocol=args.protocol,
        allow_missing_samples=args.allow_missing_samples, max_range=args.max_range,
    )
    out = stream if stream is not None else sys.stdout
    out.write(format_report(report))
    if args.out:
        write_json_atomic(args.out, report.to_dict())
        out.write(f"metrics written to {args.out}\n")
    return 0
