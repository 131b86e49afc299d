"""Each stage's own compute time in its output metadata, so work and bookkeeping can be told apart.

A step's duration in Dagster's event log includes its event writes, input loading and output
handling; `compute_s` is the wall time of the asset function's body alone (every partition of
the run shares it). bench/bench_pipeline.py reads it to report Dagster's share of a run.
"""

import functools
import time
from collections.abc import Callable
from typing import Any

import dagster as dg

COMPUTE_KEY = "compute_s"


def timed(fn: Callable[..., Any]) -> Callable[..., Any]:
    """`fn` (an asset's compute function, context first), its wall time added as `compute_s` output metadata."""

    @functools.wraps(fn)
    def step(context: dg.AssetExecutionContext, *args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        value = fn(context, *args, **kwargs)
        context.add_output_metadata({COMPUTE_KEY: round(time.perf_counter() - start, 4)})
        return value

    return step
