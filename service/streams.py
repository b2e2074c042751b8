"""Client streams with a read timeout, and the status of a call whose client went away.

Why: grpc's synchronous request iterator blocks without a timeout, so a stream that opens and
never sends held its server thread forever. `timed_requests` reads the iterator on a helper
thread, one message at a time and only when the handler asks for the next one (so HTTP/2 flow
control still pushes back exactly as before), and gives up after `timeout_s` without a
complete message with DEADLINE_EXCEEDED naming stream_read_timeout_s. When the client cancels
or its deadline passes, the iterator raises grpc.RpcError (or simply ends): both become
`Cancelled` / `DeadlineExceeded`, never an "unhandled" INTERNAL, and never a normal end (the
frames a cancelled stream still had in flight are not fused).
"""
from __future__ import annotations

import queue
import threading
from typing import Iterable, Iterator, TypeVar

import grpc

from matmap.service.errors import Cancelled, DeadlineExceeded

T = TypeVar("T")
_END = object()


class StreamIdle(DeadlineExceeded):
    """No complete message within stream_read_timeout_s (the messages before it were fine)."""

    reason = "STREAM_IDLE"


def gone(context) -> Exception | None:
    """Cancelled / DeadlineExceeded when the call is no longer active (client cancelled, deadline
    passed), else None."""
    if context.is_active():
        return None
    remaining = context.time_remaining()
    if remaining is not None and remaining <= 0:
        return DeadlineExceeded("the call's deadline passed (client deadline)")
    return Cancelled("the client cancelled the call")


def timed_requests(request_iterator: Iterable[T], context, timeout_s: float) -> Iterator[T]:
    """The requests of a client stream; DeadlineExceeded when none arrives within timeout_s."""
    want = threading.Semaphore(0)
    out: queue.Queue = queue.Queue()
    stop = threading.Event()
    iterator = iter(request_iterator)

    def reader() -> None:
        while True:
            want.acquire()
            if stop.is_set():
                return
            try:
                out.put((True, next(iterator)))
            except StopIteration:
                out.put((True, _END))
                return
            except BaseException as exc:  # noqa: BLE001 - handed to the handler thread
                out.put((False, exc))
                return

    thread = threading.Thread(target=reader, name="matmap-stream-reader", daemon=True)
    thread.start()
    index = 0
    try:
        while True:
            want.release()
            try:
                ok, item = out.get(timeout=timeout_s)
            except queue.Empty:
                raise StreamIdle(
                    f"no complete message for {timeout_s:g} s after message {index} (stream_read_timeout_s, "
                    "MATMAP_STREAM_READ_TIMEOUT_S); send messages more often or open a new stream") from None
            if not ok:
                raise gone(context) or (item if not isinstance(item, grpc.RpcError)
                                        else Cancelled(f"the stream broke: {item}"))
            if item is _END:
                problem = gone(context)
                if problem is not None:  # the iterator ends quietly on some cancellations
                    raise problem
                return
            index += 1
            yield item
    finally:
        stop.set()
        want.release()  # a reader waiting for the next request ends; one inside next() ends with the call
