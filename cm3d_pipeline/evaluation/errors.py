"""Errors raised by the evaluation code; each message names the file, sample, box and field."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from cm3d_pipeline.errors import Cm3dError


class EvaluationInputError(Cm3dError):
    """A ground-truth or prediction file (or in-memory document) is malformed.

    Args:
        source: The file path, or a label such as "predictions" for in-memory documents.
        problem: What is wrong, in words.
        sample_token: The sample at fault, if any.
        box_index: Index of the box within its sample's list, if any.
        field: The JSON field at fault, if any.
    """

    def __init__(
        self,
        source: str | Path,
        problem: str,
        *,
        sample_token: str | None = None,
        box_index: int | None = None,
        field: str | None = None,
    ) -> None:
        self.source = str(source)
        self.problem = problem
        self.sample_token = sample_token
        self.box_index = box_index
        self.field = field
        where = [f"file {self.source}"]
        if sample_token is not None:
            where.append(f"sample {sample_token!r}")
        if box_index is not None:
            where.append(f"box {box_index}")
        if field is not None:
            where.append(f"field {field!r}")
        super().__init__(f"{', '.join(where)}: {problem}")


class SampleMismatchError(Cm3dError):
    """Predictions and ground truth do not cover the same samples.

    Args:
        source: The prediction file (or label).
        unknown: Prediction sample tokens that the ground truth does not have.
        missing: Ground-truth sample tokens that the predictions do not list.
    """

    def __init__(self, source: str | Path, *, unknown: Sequence[str], missing: Sequence[str]) -> None:
        self.source = str(source)
        self.unknown = list(unknown)
        self.missing = list(missing)
        parts = []
        if self.unknown:
            parts.append(
                f"{len(self.unknown)} prediction sample token(s) are not in the ground truth: "
                f"{_preview(self.unknown)}"
            )
        if self.missing:
            parts.append(
                f"{len(self.missing)} ground-truth sample(s) are missing from the predictions "
                f"(list every sample, with an empty list when it has no boxes, or pass "
                f"--allow-missing-samples to evaluate the intersection): {_preview(self.missing)}"
            )
        super().__init__(f"file {self.source}: " + "; ".join(parts))


class TooManyBoxesError(Cm3dError):
    """A sample has more predictions than the protocol allows (counted before any filtering)."""

    def __init__(self, source: str | Path, sample_token: str, count: int, limit: int) -> None:
        self.source = str(source)
        self.sample_token = sample_token
        self.count = count
        self.limit = limit
        super().__init__(
            f"file {self.source}, sample {sample_token!r}: {count} predicted boxes, but only "
            f"<= {limit} boxes per sample are allowed (counted before range filtering)"
        )


class EvaluationConfigError(Cm3dError):
    """An evaluation configuration is inconsistent (unknown class, bad threshold, ...)."""


def _preview(tokens: Sequence[str], limit: int = 10) -> str:
    shown = ", ".join(repr(t) for t in tokens[:limit])
    return shown + (f", ... ({len(tokens) - limit} more)" if len(tokens) > limit else "")
