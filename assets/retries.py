"""Retries of the I/O-bound steps: transient object-store errors are retried with backoff, bad data never.

Every step that reads sensor logs or the label store (the per-frame stages, scene_manifest, the
scene rollups) is wrapped by `retry_transient`: an error that is transient
(`storage.is_transient`: a dropped connection, a timeout, an object store's 5xx or throttling,
also when wrapped in one of our errors) asks Dagster to retry the step (`dagster.RetryRequested`)
up to MAX_RETRIES times, after RETRY_DELAY_S * 2**retry (2, 4, 8 s) +-50 % jitter, so that
parallel steps do not retry in step; the last attempt's error is raised as it is. Any other
error (a bad log, a missing file, a setting out of range, a bug) fails at once with its own type
and message. Dagster's `RetryPolicy` is not used: it would retry bad data as well.
"""

import functools
import random
from collections.abc import Callable
from typing import Any

import dagster as dg

from assets.timing import timed
from cm3d_pipeline.storage import is_transient

MAX_RETRIES = 3
RETRY_DELAY_S = 2.0


def retry_delay_s(retry_number: int) -> float:
    """Seconds before retry `retry_number + 1`: exponential backoff with +-50 % jitter."""
    return RETRY_DELAY_S * 2 ** retry_number * random.uniform(0.5, 1.5)


def retry_transient(fn: Callable[..., Any]) -> Callable[..., Any]:
    """`fn` (an asset's compute function, context first), retried by Dagster on transient errors only."""

    @functools.wraps(fn)
    def step(context: dg.AssetExecutionContext, *args: Any, **kwargs: Any) -> Any:
        try:
            return fn(context, *args, **kwargs)
        except Exception as exc:
            retry = context.retry_number
            if not is_transient(exc) or retry >= MAX_RETRIES:
                raise
            wait = retry_delay_s(retry)
            context.log.warning(f"transient error, retry {retry + 1} of {MAX_RETRIES} in {wait:.1f} s: {exc}")
            raise dg.RetryRequested(max_retries=MAX_RETRIES, seconds_to_wait=wait) from exc

    return step


def io_asset(**asset_kwargs: Any) -> Callable[[Callable[..., Any]], dg.AssetsDefinition]:
    """`dg.asset(**asset_kwargs)` of an I/O-bound step, retried on transient errors (retry_transient),
    its compute time in its metadata (assets/timing.py)."""

    def decorate(fn: Callable[..., Any]) -> dg.AssetsDefinition:
        return dg.asset(**asset_kwargs)(timed(retry_transient(fn)))

    return decorate
