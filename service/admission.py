"""Who may hold what: per-client quotas, the open-stream cap, and the server's thread budget.

Why: grpc's synchronous server runs every call on a pool thread for the call's whole life,
and its `maximum_concurrent_rpcs` refuses *every* call beyond the cap, grpc.health.v1
included: ~44 streams that opened and never sent locked everyone out and would have made
Kubernetes restart a healthy pod. So admission is ours, per class of method, and the pool is
sized so that admitted work can never take the last thread:

  threads = max_open_streams                                    (streams: idle ones time out)
          + max_concurrent_requests + max_queue                 (unary inference, running + queued)
          + max_concurrent_map_requests + max_map_queue         (map calls, running + queued)
          + spare_threads                                       (health, reflection, GetModelInfo,
                                                                 ListSessions, refusals)

Everything beyond those limits is refused at once (RESOURCE_EXHAUSTED naming the limit), so a
refused call holds its thread for microseconds. Quotas are keyed on the client identity
(`client_key`): the authenticated client name, or the peer's address when authentication is
off (one quota per robot host; behind a proxy all callers share the proxy's).
"""
from __future__ import annotations

import threading
from contextlib import contextmanager
from typing import Iterator, Optional

from matmap.service.errors import ResourceExhausted

STREAM_RPCS = frozenset({"StreamSegment", "IntegrateFrames", "IntegrateStream"})
# Never limited by these quotas (cheap, and what operators and balancers need to see):
FREE_RPCS = frozenset({"GetModelInfo", "ListSessions"})


def peer_host(peer: str) -> str:
    """'ipv4:10.0.0.5:53412' -> 'ipv4:10.0.0.5', 'ipv6:[::1]:5000' -> 'ipv6:[::1]', 'unix:/s' as is."""
    if peer.startswith(("ipv4:", "ipv6:")):
        return peer.rsplit(":", 1)[0]
    return peer or "unknown-peer"


def client_key(context, tokens: dict[str, str]) -> str:
    """Quota identity: the authenticated client (service.auth), else the peer's address."""
    from matmap.service import auth
    if tokens:
        return "client:" + auth.identity(context, tokens)
    return "peer:" + peer_host(context.peer() or "")


def worker_threads(settings) -> int:
    """Server pool size: everything admission can let in, plus spare threads (module docstring)."""
    return (settings.max_open_streams + settings.max_concurrent_requests + settings.max_queue
            + settings.max_concurrent_map_requests + settings.max_map_queue + settings.spare_threads)


class Quotas:
    """Per-client calls and streams in flight, and the server-wide open-stream count."""

    def __init__(self, settings, metrics=None) -> None:
        self.max_calls = settings.max_calls_per_client
        self.max_streams = settings.max_streams_per_client
        self.max_open_streams = settings.max_open_streams
        self._lock = threading.Lock()
        self._calls: dict[str, int] = {}
        self._streams: dict[str, int] = {}
        self._open_streams = 0
        self._metrics = metrics

    @property
    def open_streams(self) -> int:
        return self._open_streams

    def _reject(self, reason: str, message: str) -> ResourceExhausted:
        if self._metrics is not None:
            self._metrics.rejected.labels(reason).inc()
        return ResourceExhausted(message)

    @contextmanager
    def call(self, rpc: str, key: str) -> Iterator[None]:
        """Hold one unary call, or one stream, of client `key` for the body. Streams count only
        against the stream quotas, so a client's open streams never block its unary calls."""
        if rpc in FREE_RPCS:
            yield
            return
        stream = rpc in STREAM_RPCS
        with self._lock:
            if stream:
                streams = self._streams.get(key, 0)
                if streams >= self.max_streams:
                    raise self._reject("client_streams", f"this client ({key}) already has {streams} streams "
                                       f"open (max_streams_per_client={self.max_streams}, "
                                       "MATMAP_MAX_STREAMS_PER_CLIENT); close one first")
                if self._open_streams >= self.max_open_streams:
                    raise self._reject("open_streams", f"{self._open_streams} streams are open on this server "
                                       f"(max_open_streams={self.max_open_streams}, MATMAP_MAX_OPEN_STREAMS); "
                                       "retry with backoff")
                self._streams[key] = streams + 1
                self._open_streams += 1
            else:
                calls = self._calls.get(key, 0)
                if calls >= self.max_calls:
                    raise self._reject("client_calls", f"this client ({key}) already has {calls} calls in flight "
                                       f"(max_calls_per_client={self.max_calls}, MATMAP_MAX_CALLS_PER_CLIENT); "
                                       "wait for one to finish")
                self._calls[key] = calls + 1
        try:
            yield
        finally:
            with self._lock:
                if stream:
                    self._drop(self._streams, key)
                    self._open_streams -= 1
                else:
                    self._drop(self._calls, key)

    @staticmethod
    def _drop(table: dict[str, int], key: str) -> None:
        left = table.get(key, 0) - 1
        if left > 0:
            table[key] = left
        else:
            table.pop(key, None)

    def in_flight(self, key: Optional[str] = None) -> int:
        with self._lock:
            return sum(self._calls.values()) if key is None else self._calls.get(key, 0)
