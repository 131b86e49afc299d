"""Small helpers shared by the benchmark scripts: timing and writing results."""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path
from typing import Callable

RESULTS = Path(__file__).resolve().parent / "results"


def best_of(fn: Callable[[], object], repeats: int = 3) -> float:
    """Fastest wall time in seconds of `repeats` calls of fn (the usual noise-robust figure)."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def write_results(name: str, figures: dict) -> Path:
    """Write figures (plus machine facts) to bench/results/<name>.json atomically; return the path."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    figures = {"machine": {"cpu_count": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()}, **figures}
    path = RESULTS / f"{name}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(figures, indent=2))
    os.replace(tmp, path)
    return path
