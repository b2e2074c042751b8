"""Admission control: at most `max_concurrent` calls do heavy work (inference, integration)
at once, at most `max_queue` wait for a slot, and the rest get RESOURCE_EXHAUSTED at once
(Triton-style bounded queue: a congested robot network must not pile up unbounded work).
A waiting call gives up at its gRPC deadline with DEADLINE_EXCEEDED.

One limiter per class of work (inference; map calls) so that cheap queries are not queued
behind inference. A slot may also hold the call's memory estimate in the process-wide
`service.budgets.MemoryLedger`, taken after the concurrency slot and given back with it.
"""
from __future__ import annotations

import threading
import time
from contextlib import contextmanager

from matmap.service.errors import DeadlineExceeded, ResourceExhausted, Unavailable
from matmap.service.budgets import MemoryLedger
from matmap.service.metrics import Metrics


class Limiter:
    def __init__(self, max_concurrent: int, max_queue: int, metrics: Metrics | None = None, *,
                 settings: tuple[str, str] = ("max_concurrent_requests", "max_queue"),
                 memory: MemoryLedger | None = None, publish: bool = True) -> None:
        self.max_concurrent = max_concurrent
        self.max_queue = max_queue
        self.settings = settings
        self.memory = memory
        self._publish_gauges = publish
        self._cond = threading.Condition()
        self._running = 0
        self._waiting = 0
        self._closed = False
        self._metrics = metrics

    def _publish(self) -> None:
        if self._metrics is not None and self._publish_gauges:
            self._metrics.inflight.set(self._running)
            self._metrics.queue_depth.set(self._waiting)

    @property
    def running(self) -> int:
        return self._running

    @property
    def waiting(self) -> int:
        return self._waiting

    def close(self) -> None:
        """Draining: refuse new work (UNAVAILABLE), let running work finish."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        if self.memory is not None:
            self.memory.close()

    @contextmanager
    def slot(self, time_remaining_s: float | None = None, *, wait_beyond_queue: bool = False,
             cost_bytes: int = 0, what: str = "this call"):
        """Hold one slot for the `with` body. `time_remaining_s`: the call's deadline budget.

        `wait_beyond_queue`: streams (already admitted, one message in flight each, bounded by
        the server's thread pool) wait for a slot instead of being refused mid-stream.
        `cost_bytes`: the call's memory estimate, held in the ledger while the slot is.
        """
        deadline = None if time_remaining_s is None else time.monotonic() + time_remaining_s
        with self._cond:
            if self._closed:
                raise Unavailable("server is draining; retry on another replica")
            if self._running >= self.max_concurrent:
                if self._waiting >= self.max_queue and not wait_beyond_queue:
                    if self._metrics is not None:
                        self._metrics.rejected.labels("queue_full").inc()
                    raise ResourceExhausted(
                        f"server busy: {self._running} calls running, {self._waiting} queued (limits "
                        f"{self.settings[0]}={self.max_concurrent} + {self.settings[1]}={self.max_queue}); "
                        f"retry with backoff")
                self._waiting += 1
                self._publish()
                try:
                    while self._running >= self.max_concurrent and not self._closed:
                        remaining = None if deadline is None else deadline - time.monotonic()
                        if remaining is not None and remaining <= 0:
                            if self._metrics is not None:
                                self._metrics.rejected.labels("deadline").inc()
                            raise DeadlineExceeded("deadline passed while queued for an inference slot")
                        self._cond.wait(remaining)
                    if self._closed:
                        raise Unavailable("server is draining; retry on another replica")
                finally:
                    self._waiting -= 1
            self._running += 1
            self._publish()
        reserved = 0
        try:
            if self.memory is not None and cost_bytes > 0:
                remaining = None if deadline is None else deadline - time.monotonic()
                self.memory.reserve_call(cost_bytes, what, remaining)
                reserved = cost_bytes
            yield
        finally:
            if reserved:
                self.memory.release_call(reserved)
            with self._cond:
                self._running -= 1
                self._publish()
                self._cond.notify()
