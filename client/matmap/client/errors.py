"""The client's one exception type: a failed call with its gRPC status code and details."""
from __future__ import annotations

from typing import Any, Optional

import grpc


class MatmapError(grpc.RpcError):
    """A matmap call that failed: `code()` (grpc.StatusCode) and `details()` (the server's
    `field: reason` text), as on grpc.RpcError, which it subclasses so `except grpc.RpcError`
    keeps working. `method` names the RPC; the original error is `__cause__`."""

    def __init__(self, code: grpc.StatusCode, details: str, *, method: str = "",
                 trailing_metadata: Any = None) -> None:
        super().__init__(f"{method + ': ' if method else ''}{code.name}: {details}")
        self._code = code
        self._details = details
        self._trailing = trailing_metadata
        self.method = method

    def code(self) -> grpc.StatusCode:
        return self._code

    def details(self) -> str:
        return self._details

    def trailing_metadata(self) -> Any:
        return self._trailing

    @property
    def retryable(self) -> bool:
        """UNAVAILABLE: the server did not do it (draining, model loading, session moved); resend."""
        return self._code == grpc.StatusCode.UNAVAILABLE

    def __str__(self) -> str:
        return self.args[0]

    def status_details(self) -> dict:
        """The google.rpc.Status details the server sent (issue 15): {"reason": ErrorInfo reason,
        "field_violations": [(field, description)], "retry_after_s": float | None}; {} when the server sent none."""
        try:
            from google.rpc import error_details_pb2, status_pb2
        except ImportError:
            return {}
        raw = next((v for k, v in (self._trailing or ()) if k == "grpc-status-details-bin"), None)
        if raw is None:
            return {}
        status = status_pb2.Status.FromString(raw)
        out: dict = {"reason": "", "field_violations": [], "retry_after_s": None}
        for detail in status.details:
            if detail.Is(error_details_pb2.ErrorInfo.DESCRIPTOR):
                info = error_details_pb2.ErrorInfo()
                detail.Unpack(info)
                out["reason"] = info.reason
            elif detail.Is(error_details_pb2.BadRequest.DESCRIPTOR):
                bad = error_details_pb2.BadRequest()
                detail.Unpack(bad)
                out["field_violations"] = [(v.field, v.description) for v in bad.field_violations]
            elif detail.Is(error_details_pb2.RetryInfo.DESCRIPTOR):
                retry = error_details_pb2.RetryInfo()
                detail.Unpack(retry)
                out["retry_after_s"] = retry.retry_delay.ToNanoseconds() / 1e9
        return out

    @classmethod
    def from_rpc(cls, exc: grpc.RpcError, method: str = "") -> "MatmapError":
        if isinstance(exc, MatmapError):
            return exc
        code = exc.code() if hasattr(exc, "code") else None
        details = exc.details() if hasattr(exc, "details") else None
        trailing: Optional[Any] = exc.trailing_metadata() if hasattr(exc, "trailing_metadata") else None
        return cls(code if isinstance(code, grpc.StatusCode) else grpc.StatusCode.UNKNOWN,
                   details if isinstance(details, str) else str(exc), method=method, trailing_metadata=trailing)
