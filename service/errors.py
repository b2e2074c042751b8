"""One domain error tree, mapped to gRPC status codes in exactly one place (`status_of`).

Service code raises these (never `context.abort` directly); `service.servicers` turns them
into statuses. `InvalidArgument` always names the offending request field (dotted path, e.g.
`frame.depth.depth_scale`) so a robot's log says what to fix.

The mapper's typed errors (mapper.errors) cross the seam here too, translated once by
`domain_error`: OutOfRangeError -> OUT_OF_RANGE, BadGeometryError -> INVALID_ARGUMENT,
OverBudgetError -> RESOURCE_EXHAUSTED, SnapshotError -> FAILED_PRECONDITION. Anything else
(a plain ValueError out of the mapper included) is a bug: INTERNAL.
"""
from __future__ import annotations

import grpc

from matmap.mapper import errors as mapper_errors


class MatmapError(Exception):
    """Base of every error the service reports to a caller."""

    code: grpc.StatusCode = grpc.StatusCode.INTERNAL

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class InvalidArgument(MatmapError):
    """A request field is malformed; `field` is its dotted path in the request."""

    code = grpc.StatusCode.INVALID_ARGUMENT

    def __init__(self, field: str, problem: str) -> None:
        super().__init__(f"{field}: {problem}")
        self.field = field
        self.problem = problem


class NotFound(MatmapError):
    code = grpc.StatusCode.NOT_FOUND


class AlreadyExists(MatmapError):
    code = grpc.StatusCode.ALREADY_EXISTS


class FailedPrecondition(MatmapError):
    """The request is well formed but the session/server state does not allow it."""

    code = grpc.StatusCode.FAILED_PRECONDITION


class OutOfRange(MatmapError):
    """A value beyond what the map can hold (a pose past its extent); the message names the field."""

    code = grpc.StatusCode.OUT_OF_RANGE


class ResourceExhausted(MatmapError):
    """Over a configured limit (concurrency, queue, sessions, voxels)."""

    code = grpc.StatusCode.RESOURCE_EXHAUSTED


class Unauthenticated(MatmapError):
    code = grpc.StatusCode.UNAUTHENTICATED


class DeadlineExceeded(MatmapError):
    code = grpc.StatusCode.DEADLINE_EXCEEDED


class Cancelled(MatmapError):
    """The client cancelled the call (or closed its stream) before it was done; logged, not an error."""

    code = grpc.StatusCode.CANCELLED


class Unavailable(MatmapError):
    """Not ready (model loading) or draining for shutdown; the client may retry elsewhere."""

    code = grpc.StatusCode.UNAVAILABLE


class Unimplemented(MatmapError):
    code = grpc.StatusCode.UNIMPLEMENTED


class Internal(MatmapError):
    code = grpc.StatusCode.INTERNAL


# the mapper's typed errors -> this tree (first match wins; order: most specific first)
_MAPPER_ERRORS: tuple[tuple[type, type], ...] = (
    (mapper_errors.SnapshotError, FailedPrecondition),
    (mapper_errors.OutOfRangeError, OutOfRange),
    (mapper_errors.BadArgumentError, InvalidArgument),   # BadGeometryError included
    (mapper_errors.OverBudgetError, ResourceExhausted),
)
# what handlers may let through to the seam as a client-facing error (for `except DOMAIN_ERRORS`)
DOMAIN_ERRORS: tuple[type, ...] = (MatmapError, mapper_errors.MapperError)


def domain_error(exc: BaseException) -> MatmapError | None:
    """The service error a caller sees for `exc`: itself for a MatmapError, the translation of
    a mapper error (its message keeps the field it names), None for a bug."""
    if isinstance(exc, MatmapError):
        return exc
    for mapper_type, service_type in _MAPPER_ERRORS:
        if isinstance(exc, mapper_type):
            if service_type is InvalidArgument:
                error: MatmapError = InvalidArgument(exc.field or "request", exc.problem)
            else:
                error = service_type(str(exc))
            error.__cause__ = exc
            return error
    return None


def status_of(exc: BaseException) -> tuple[grpc.StatusCode, str]:
    """The (status code, message) a caller sees for an exception raised by a handler.

    Domain errors keep their code, mapper errors get theirs (domain_error); anything else is
    INTERNAL with the exception type only (details go to the server log, not to the caller).
    """
    error = domain_error(exc)
    if error is not None:
        return error.code, error.message
    return grpc.StatusCode.INTERNAL, f"internal error ({type(exc).__name__}); see the server log"
