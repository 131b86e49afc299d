"""The `cm3d` command line: one subcommand per user-facing job (see docs/cli.md).

Each subcommand lives beside the code it drives, in a module with `add_arguments(parser)` and
`run(args) -> int`; those modules import their heavy dependencies inside `run` so that
`cm3d --help` stays fast.
"""

from __future__ import annotations

import argparse
import os
import logging
import sys
from typing import Any, Callable

from cm3d_pipeline.errors import Cm3dError
from cm3d_pipeline.orchestration.quiet import quiet_dagster

Command = tuple[Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], Any], str]


def _commands() -> dict[str, Command]:
    from cm3d_pipeline.commands import ablation, demo, label, materialize, register, study
    from cm3d_pipeline.commands import evaluate as eval_command
    from cm3d_pipeline.commands import export as export_command
    from cm3d_pipeline.commands import import_logs as import_command
    from cm3d_pipeline.commands import synth as synth_command
    from cm3d_pipeline.commands import train as training_command

    def module(m: Any, help_text: str) -> Command:
        return (m.add_arguments, m.run, help_text)

    return {
        "demo": module(demo, "generate synthetic scenes and run the labeling DAG through Dagster, offline"),
        "import": module(import_command, "convert a dataset (nuScenes, Argoverse 2, nuScenes sample) to cm3d MCAP logs"),
        "synth": module(synth_command, "generate seeded synthetic scenes as cm3d MCAP logs"),
        "label": module(label, "label a folder of logs through Dagster ($DAGSTER_HOME): every per-frame stage, rollups, metrics"),
        "materialize": module(materialize, "run a Dagster asset selection per scene: scene-level assets, then per-frame ones"),
        "register": module(register, "add the logs of a folder as scene/frame partitions of the Dagster instance ($DAGSTER_HOME)"),
        "eval": module(eval_command, "evaluate nuScenes-format predictions against ground truth"),
        "export": module(export_command, "write pseudo-labels as nuScenes results JSON or Foxglove-viewable MCAP"),
        "ablation": module(ablation, "regenerate the refinement ablation table (labeling DAG per configuration)"),
        "train": (training_command.add_train_arguments, training_command.run_train,
                  "train a detector (CenterPoint; BEVFusion, BEVFusion-C with --model) on a box asset of the label store"),
        "predict": (training_command.add_predict_arguments, training_command.run_predict,
                    "run a trained detector over the logs' keyframes and write nuScenes results JSON"),
        "study": module(study, "regenerate a study through Dagster: label-efficiency (scratch vs pseudo-label pre-training)"),
    }


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser (exposed for docs and tests)."""
    parser = argparse.ArgumentParser(prog="cm3d", description="CM3D shelf-supervised 3D pseudo-labeling pipeline")
    parser.add_argument("-v", "--verbose", action="store_true",
                        help="debug logging, with Dagster's beta warnings and migration lines (hidden by default)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (add_arguments, run, help_text) in _commands().items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        add_arguments(p)
        p.set_defaults(_run=run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `cm3d` console script; returns the process exit code."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(message)s")
    if args.verbose:
        os.environ["CM3D_VERBOSE"] = "1"
    quiet_dagster()
    try:
        code = int(args._run(args) or 0)
        sys.stdout.flush()  # here, not at interpreter exit, so that a closed pipe is caught below
        return code
    except Cm3dError as exc:
        print(f"cm3d {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader went away (`cm3d eval ... | head`): stop quietly
        _silence_stdout()
        return 1


def _silence_stdout() -> None:
    """Point stdout at /dev/null, so that the interpreter's final flush does not fail on the closed pipe."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # stdout is not a real file (a test's capture)
        pass
    finally:
        os.close(devnull)


if __name__ == "__main__":
    sys.exit(main())
