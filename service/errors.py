"""One domain error tree, mapped to gRPC status codes in exactly one place (`status_of`).

Service code raises these (never `context.abort` directly); `service.servicers` turns them
into statuses. `InvalidArgument` always names the offending request field (dotted path, e.g.
`frame.depth.depth_scale`) so a robot's log says what to fix.
"""
from __future__ import annotations

import grpc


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


class ResourceExhausted(MatmapError):
    """Over a configured limit (concurrency, queue, sessions, voxels)."""

    code = grpc.StatusCode.RESOURCE_EXHAUSTED


class Unauthenticated(MatmapError):
    code = grpc.StatusCode.UNAUTHENTICATED


class DeadlineExceeded(MatmapError):
    code = grpc.StatusCode.DEADLINE_EXCEEDED


class Unavailable(MatmapError):
    """Not ready (model loading) or draining for shutdown; the client may retry elsewhere."""

    code = grpc.StatusCode.UNAVAILABLE


class Unimplemented(MatmapError):
    code = grpc.StatusCode.UNIMPLEMENTED


class Internal(MatmapError):
    code = grpc.StatusCode.INTERNAL


def status_of(exc: BaseException) -> tuple[grpc.StatusCode, str]:
    """The (status code, message) a caller sees for an exception raised by a handler.

    Domain errors keep their code; anything else is INTERNAL with the exception type only
    (details go to the server log, not to the caller).
    """
    if isinstance(exc, MatmapError):
        return exc.code, exc.message
    return grpc.StatusCode.INTERNAL, f"internal error ({type(exc).__name__}); see the server log"
