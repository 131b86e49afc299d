"""One torchrun process of a multi-process training run: `python -m cm3d_pipeline.training.torchrun_worker JOB_DIR`.

Started by `distributed.train_under_torchrun`, which wrote JOB_DIR/job.json (config, frames,
paths, device). Each process builds the same training set and joins the process group inside
`train_detector`; rank 0 writes the checkpoint and train.json.
"""

from __future__ import annotations

import json
import logging
import os
import sys
from pathlib import Path

from cm3d_pipeline.errors import Cm3dError
from cm3d_pipeline.training.config import TrainingConfig
from cm3d_pipeline.training.distributed import JOB_FILE
from cm3d_pipeline.training.split import frames_from_json
from cm3d_pipeline.training.trainer import train_detector
from cm3d_pipeline.training.training_set import build_training_set


def main(argv: list[str] | None = None) -> int:
    """Run the job in JOB_DIR (argv[0]); 0 on success, 2 with a one-line error on bad input."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m cm3d_pipeline.training.torchrun_worker JOB_DIR (started by torchrun)", file=sys.stderr)
        return 2
    rank = int(os.environ.get("RANK", "0"))
    logging.basicConfig(level=logging.INFO if rank == 0 else logging.WARNING, format="%(message)s")
    try:
        job = json.loads((Path(args[0]) / JOB_FILE).read_text())
        config = TrainingConfig.from_dict(job["config"])
        data = build_training_set(job["log_dir"], job["label_root"], job["targets"], config,
                                  frames=list(frames_from_json(job["frames"])))
        train_detector(config, data, job["run_dir"], init=job["init"], device=job["device"], restart=job["restart"])
    except Cm3dError as exc:
        print(f"rank {rank}: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
