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

    @classmethod
    def from_rpc(cls, exc: grpc.RpcError, method: str = "") -> "MatmapError":
        if isinstance(exc, MatmapError):
            return exc
        code = exc.code() if hasattr(exc, "code") else None
        details = exc.details() if hasattr(exc, "details") else None
        trailing: Optional[Any] = exc.trailing_metadata() if hasattr(exc, "trailing_metadata") else None
        return cls(code if isinstance(code, grpc.StatusCode) else grpc.StatusCode.UNKNOWN,
                   details if isinstance(details, str) else str(exc), method=method, trailing_metadata=trailing)
