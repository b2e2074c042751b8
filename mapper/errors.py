"""The mapper's typed errors: what a caller did wrong, as a type, so the service maps it once.

Why a tree: the service turns exactly these into client statuses (service.errors.status_of:
OutOfRangeError -> OUT_OF_RANGE, BadArgumentError (and BadGeometryError) -> INVALID_ARGUMENT, OverBudgetError ->
RESOURCE_EXHAUSTED, SnapshotError -> FAILED_PRECONDITION); any other exception out of the
mapper is a bug (INTERNAL). Each subclasses ValueError where the mapper used to raise a plain
ValueError, so existing `except ValueError` callers keep working.

`field` names the argument (or, when the caller passed one, the request field) at fault;
`problem` is the message without it.
"""
from __future__ import annotations


class MapperError(Exception):
    """Base of the mapper's typed errors."""

    def __init__(self, problem: str, field: str | None = None) -> None:
        super().__init__(f"{field}: {problem}" if field else problem)
        self.field = field
        self.problem = problem


class OutOfRangeError(MapperError, ValueError):
    """A point, pose or region lies beyond what the map can represent (its key range)."""


class BadArgumentError(MapperError, ValueError):
    """A value outside what the argument allows (e.g. a query's min_confidence outside [0, 1])."""


class BadGeometryError(BadArgumentError):
    """Intrinsics, a pose, a rotation or a region that is no real camera / rigid transform / shape."""


class OverBudgetError(MapperError):
    """The work would exceed a configured budget (voxels, bytes); nothing was changed."""


class SnapshotError(MapperError, ValueError):
    """A snapshot that is corrupt, truncated, foreign, from a newer matmap, or over a limit."""
