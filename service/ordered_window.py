"""The in-order stream window: up to N items in flight on helper threads, answered in the order
they came (StreamSegment, IntegrateFrames and any other streaming handler).

Why one copy: both streaming servicers had their own deque + pool + cancel-on-exit loop. A
handler reads the next request only while the window has room, so HTTP/2 flow control still
pushes back on a fast sender; the oldest item is finished first, so answers keep their order.

    with InOrderWindow(limit, threads=window, name="matmap-stream") as w:
        for request in requests:
            w.submit(tag, fn, *args)      # fn runs on a helper thread; fn=None: nothing to run
            if w.full():
                tag, future = w.pop()     # the oldest; future is None when nothing ran
        for tag, future in w.drain(): ...
On exit, futures not yet started are cancelled and running ones are waited for.
"""
from __future__ import annotations

from collections import deque
from concurrent import futures
from typing import Any, Callable, Iterator, Optional


class InOrderWindow:
    def __init__(self, limit: int, *, threads: int, name: str) -> None:
        self.limit = max(1, int(limit))
        self._pool = futures.ThreadPoolExecutor(max(1, int(threads)), thread_name_prefix=name)
        self._pending: deque = deque()

    def __enter__(self) -> "InOrderWindow":
        return self

    def __exit__(self, *exc) -> None:
        for _, future in self._pending:  # let running work end before the pool closes
            if future is not None:
                future.cancel()
        self._pool.shutdown(wait=True)

    def __len__(self) -> int:
        return len(self._pending)

    def submit(self, tag: Any, fn: Optional[Callable] = None, *args: Any, **kwargs: Any) -> None:
        self._pending.append((tag, None if fn is None else self._pool.submit(fn, *args, **kwargs)))

    def full(self) -> bool:
        return len(self._pending) >= self.limit

    def pop(self) -> tuple[Any, Optional[futures.Future]]:
        return self._pending.popleft()

    def drain(self) -> Iterator[tuple[Any, Optional[futures.Future]]]:
        while self._pending:
            yield self._pending.popleft()
