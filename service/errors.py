"""One domain error tree, mapped to gRPC status codes in exactly one place (`status_of`).

Service code raises these (never `context.abort` directly); `service.servicers` turns them
into statuses. `InvalidArgument` always names the offending request field (dotted path, e.g.
`frame.depth.depth_scale`) so a robot's log says what to fix.

The mapper's typed errors (mapper.errors) cross the seam here too, translated once by
`domain_error`: OutOfRangeError -> OUT_OF_RANGE, BadGeometryError -> INVALID_ARGUMENT,
OverBudgetError -> RESOURCE_EXHAUSTED, SnapshotError -> FAILED_PRECONDITION. Anything else
(a plain ValueError out of the mapper included) is a bug: INTERNAL.

Rich details (google.rpc.Status in the `grpc-status-details-bin` trailer, via grpcio-status),
so a C++ or Node client needs no string parsing: every error carries an ErrorInfo (domain
"matmap.dev", `reason` a stable string from REASONS, metadata {"field": ...} when a field is at
fault); INVALID_ARGUMENT / OUT_OF_RANGE add a BadRequest with the field violation;
RESOURCE_EXHAUSTED / UNAVAILABLE add a RetryInfo (retry_delay = the error's retry_after_s).
`frame_error` gives the same facts as a matmap.v1.FrameError (IntegrateStream's per-frame error).
"""
from __future__ import annotations

import grpc

from matmap.mapper import errors as mapper_errors


class MatmapError(Exception):
    """Base of every error the service reports to a caller."""

    code: grpc.StatusCode = grpc.StatusCode.INTERNAL
    reason: str = "INTERNAL"             # stable ErrorInfo reason (REASONS); a subclass or instance may refine it
    retry_after_s: float | None = None   # RetryInfo on RESOURCE_EXHAUSTED / UNAVAILABLE
    field: str | None = None             # the request field at fault, when one is

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class InvalidArgument(MatmapError):
    """A request field is malformed; `field` is its dotted path in the request."""

    code = grpc.StatusCode.INVALID_ARGUMENT
    reason = "INVALID_FIELD"

    def __init__(self, field: str, problem: str) -> None:
        super().__init__(f"{field}: {problem}")
        self.field = field
        self.problem = problem


class NotFound(MatmapError):
    code = grpc.StatusCode.NOT_FOUND
    reason = "NOT_FOUND"


class AlreadyExists(MatmapError):
    code = grpc.StatusCode.ALREADY_EXISTS
    reason = "ALREADY_EXISTS"


class FailedPrecondition(MatmapError):
    """The request is well formed but the session/server state does not allow it."""

    code = grpc.StatusCode.FAILED_PRECONDITION
    reason = "FAILED_PRECONDITION"


class OutOfRange(MatmapError):
    """A value beyond what the map can hold (a pose past its extent); the message names the field."""

    code = grpc.StatusCode.OUT_OF_RANGE
    reason = "OUT_OF_MAP_EXTENT"


class ResourceExhausted(MatmapError):
    """Over a configured limit (concurrency, queue, sessions, voxels)."""

    code = grpc.StatusCode.RESOURCE_EXHAUSTED
    reason = "OVER_BUDGET"
    retry_after_s = 1.0


class Unauthenticated(MatmapError):
    code = grpc.StatusCode.UNAUTHENTICATED
    reason = "UNAUTHENTICATED"


class DeadlineExceeded(MatmapError):
    code = grpc.StatusCode.DEADLINE_EXCEEDED
    reason = "DEADLINE_EXCEEDED"


class Cancelled(MatmapError):
    """The client cancelled the call (or closed its stream) before it was done; logged, not an error."""

    code = grpc.StatusCode.CANCELLED
    reason = "CANCELLED"


class Unavailable(MatmapError):
    """Not ready (model loading) or draining for shutdown; the client may retry elsewhere."""

    code = grpc.StatusCode.UNAVAILABLE
    reason = "UNAVAILABLE"
    retry_after_s = 2.0


class Unimplemented(MatmapError):
    code = grpc.StatusCode.UNIMPLEMENTED
    reason = "UNIMPLEMENTED"


class Internal(MatmapError):
    code = grpc.StatusCode.INTERNAL
    reason = "INTERNAL"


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
                error.field = getattr(exc, "field", None)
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


# ----------------------------------------------------------------------------- rich details
DOMAIN = "matmap.dev"
# every ErrorInfo reason a caller may see (stable strings: clients switch on them)
REASONS = ("INVALID_FIELD", "NOT_FOUND", "ALREADY_EXISTS", "FAILED_PRECONDITION", "OUT_OF_MAP_EXTENT",
           "OVER_BUDGET", "UNAUTHENTICATED", "DEADLINE_EXCEEDED", "STREAM_IDLE", "CANCELLED", "UNAVAILABLE",
           "UNIMPLEMENTED", "INTERNAL")


def _facts(exc: BaseException) -> tuple[grpc.StatusCode, str, str, str | None, str, float | None]:
    """(code, message, reason, field, field problem, retry_after_s) of any handler exception."""
    error = domain_error(exc)
    if error is None:
        code, message = status_of(exc)
        return code, message, "INTERNAL", None, "", None
    field = getattr(error, "field", None)
    problem = getattr(error, "problem", None) or error.message
    return error.code, error.message, error.reason, field, problem, error.retry_after_s


def status_proto(exc: BaseException):
    """google.rpc.Status (code, message, details: ErrorInfo [+ BadRequest] [+ RetryInfo])."""
    from google.protobuf import any_pb2, duration_pb2
    from google.rpc import error_details_pb2, status_pb2

    code, message, reason, field, problem, retry = _facts(exc)
    details = [error_details_pb2.ErrorInfo(reason=reason, domain=DOMAIN, metadata={"field": field} if field else {})]
    if field and code in (grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.OUT_OF_RANGE):
        details.append(error_details_pb2.BadRequest(field_violations=[
            error_details_pb2.BadRequest.FieldViolation(field=field, description=problem)]))
    if retry is not None and code in (grpc.StatusCode.RESOURCE_EXHAUSTED, grpc.StatusCode.UNAVAILABLE):
        delay = duration_pb2.Duration()
        delay.FromNanoseconds(int(retry * 1e9))
        details.append(error_details_pb2.RetryInfo(retry_delay=delay))
    packed = []
    for detail in details:
        box = any_pb2.Any()
        box.Pack(detail)
        packed.append(box)
    return status_pb2.Status(code=code.value[0], message=message, details=packed)


def abort(context, exc: BaseException) -> None:
    """End the call with exc's status and its rich details (plain code + message when
    grpcio-status is not installed)."""
    try:
        from grpc_status import rpc_status
    except ImportError:  # pragma: no cover - grpcio-status is a dependency; kept for a bare install
        code, message = status_of(exc)
        context.abort(code, message)
        return
    context.abort_with_status(rpc_status.to_status(status_proto(exc)))


def frame_error(exc: BaseException):
    """The same facts as a matmap.v1.FrameError (IntegrateStream answers a refused frame with it)."""
    from matmap.v1 import mapping_pb2

    code, message, reason, field, problem, retry = _facts(exc)
    error = mapping_pb2.FrameError(code=code.value[0], code_name=code.name, message=message, reason=reason,
                                   retry_after_s=float(retry or 0.0))
    if field:
        error.field_violations.add(field=field, description=problem)
    return error
