"""Optional bearer-token authentication, checked by ONE server interceptor.

Clients send `authorization: Bearer <token>` metadata. With no tokens configured every call
passes and the identity is "anonymous". grpc.health.v1 is exempt so that load balancers and
Kubernetes probes work without secrets. The token -> client table (Settings.tokens) gives
each robot fleet its own identity; sessions are owned by that identity.
"""
from __future__ import annotations

import hmac
from typing import Iterable

import grpc

from matmap.v1 import SESSION_HEADER  # the contract's routing header (one copy)

EXEMPT_PREFIXES = ("/grpc.health.v1.Health/",)
ANONYMOUS = "anonymous"


def _bearer(metadata: Iterable[tuple[str, str | bytes]]) -> str | None:
    for key, value in metadata or ():
        if key.lower() == "authorization":
            text = value.decode() if isinstance(value, bytes) else value
            scheme, _, token = text.partition(" ")
            if scheme.lower() == "bearer" and token:
                return token.strip()
    return None


def lookup(tokens: dict[str, str], token: str | None) -> str | None:
    """Client identity of `token` (constant-time comparison against every known token)."""
    if token is None:
        return None
    found = None
    for known, client in tokens.items():
        if hmac.compare_digest(known.encode(), token.encode()):
            found = client
    return found


def identity(context: grpc.ServicerContext, tokens: dict[str, str]) -> str:
    """The caller's client identity (the interceptor has already rejected bad tokens)."""
    if not tokens:
        return ANONYMOUS
    client = lookup(tokens, _bearer(context.invocation_metadata()))
    if client is None:  # unreachable behind the interceptor; fail closed anyway
        from matmap.service.errors import Unauthenticated
        raise Unauthenticated("missing or unknown bearer token")
    return client


def session_header(context: grpc.ServicerContext) -> str | None:
    for key, value in context.invocation_metadata() or ():
        if key == SESSION_HEADER:
            return value.decode() if isinstance(value, bytes) else value
    return None


class AuthInterceptor(grpc.ServerInterceptor):
    def __init__(self, tokens: dict[str, str]) -> None:
        self._tokens = dict(tokens)

    def intercept_service(self, continuation, handler_call_details):
        method = handler_call_details.method or ""
        if not self._tokens or method.startswith(EXEMPT_PREFIXES):
            return continuation(handler_call_details)
        if lookup(self._tokens, _bearer(handler_call_details.invocation_metadata)) is not None:
            return continuation(handler_call_details)
        handler = continuation(handler_call_details)
        return _denying(handler)


def _deny(request_or_iterator, context):
    context.abort(grpc.StatusCode.UNAUTHENTICATED, "missing or unknown bearer token (metadata 'authorization: Bearer <token>')")


def _denying(handler):
    if handler is None:
        return None
    kwargs = {"request_deserializer": handler.request_deserializer,
              "response_serializer": handler.response_serializer}
    if handler.request_streaming and handler.response_streaming:
        return grpc.stream_stream_rpc_method_handler(_deny, **kwargs)
    if handler.request_streaming:
        return grpc.stream_unary_rpc_method_handler(_deny, **kwargs)
    if handler.response_streaming:
        return grpc.unary_stream_rpc_method_handler(_deny, **kwargs)
    return grpc.unary_unary_rpc_method_handler(_deny, **kwargs)
