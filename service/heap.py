"""Give memory that closed sessions freed back to the OS (glibc `malloc_trim`, fewer arenas).

Why: glibc keeps what a process frees in its heaps for later allocations, in up to 8 heaps
("arenas") per core; the OS, a pod's cgroup memory limit and the OOM killer still count it as
resident. The memory ledger (service.budgets) assumes a closed session's memory is gone, so a
server with session churn held memory its budget did not know about. Measured by the soak
(tests/hostile/test_soak.py: 4 clients of mixed traffic, then every session closed): the server
stayed 200-330 MiB (+43..+62%) above its RSS before the sessions with no session, voxel array
or Python object left (gc found none; malloc held ~60 MiB in use and 250-450 MiB free);
`malloc_trim(0)` gave most of it back in ~10 ms (after: -12..+10% of the baseline over five
runs); fewer arenas than glibc's 16 (2 cores) made the rest repeatable and lowered the peak
under traffic (2 arenas: 733 vs 882 MiB in one comparison, then -10..+5% over four runs; one
arena: +0.4..+3.5% over four runs, calls per 2 minutes the same within the machine's noise).

- `limit_arenas(n)`: mallopt(M_ARENA_MAX, n) once at `matmap serve` start-up, before grpc and
  onnxruntime start their threads (Settings.malloc_arena_max, default 1).
- `Trimmer.request()`: called when sessions close or are evicted; a background thread trims
  once, `delay_s` after the last request (a closed session's arrays are freed only when the
  call that closed it has returned, and a burst of closes needs one trim).

Both are no-ops where the C library lacks them (musl, macOS).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import threading
import time
from typing import Optional

from matmap.service.budgets import process_rss_bytes

log = logging.getLogger(__name__)


M_ARENA_MAX = -8  # glibc malloc.h


def _libc_function(name: str):
    try:
        return getattr(ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6"), name)
    except (OSError, AttributeError):
        return None


def _malloc_trim():
    trim = _libc_function("malloc_trim")
    if trim is not None:
        trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return trim


def limit_arenas(arenas: int) -> bool:
    """Cap glibc's malloc arenas (mallopt M_ARENA_MAX) for this process; call it before threads
    start. 0, a MALLOC_ARENA_MAX environment variable (the operator's choice) or a C library
    without mallopt: unchanged. Returns whether the cap was set."""
    if arenas <= 0 or "MALLOC_ARENA_MAX" in os.environ:
        return False
    mallopt = _libc_function("mallopt")
    if mallopt is None:
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    done = bool(mallopt(M_ARENA_MAX, int(arenas)))
    log.info("malloc arenas", extra={"fields": {"malloc_arena_max": int(arenas), "set": done}})
    return done


class Trimmer:
    """Coalesced, delayed malloc_trim(0) on a daemon thread (started on the first request)."""

    def __init__(self, delay_s: float = 1.0) -> None:
        self.delay_s = delay_s
        self.trims = 0
        self._trim = _malloc_trim()
        self._wanted = threading.Event()
        self._lock = threading.Lock()
        self._thread: Optional[threading.Thread] = None

    @property
    def available(self) -> bool:
        return self._trim is not None

    def request(self) -> None:
        if self._trim is None:
            return
        self._wanted.set()
        with self._lock:
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="matmap-heap-trim", daemon=True)
                self._thread.start()

    def trim_now(self) -> int:
        """Trim at once; returns the resident bytes given back (0 where malloc_trim is missing)."""
        if self._trim is None:
            return 0
        before = process_rss_bytes()
        t0 = time.perf_counter()
        self._trim(0)
        self.trims += 1
        released = max(0, before - process_rss_bytes())
        log.info("heap trimmed", extra={"fields": {"released_bytes": released, "rss_bytes": before - released,
                                                   "ms": round((time.perf_counter() - t0) * 1e3, 1)}})
        return released

    def _run(self) -> None:
        while True:
            self._wanted.wait()
            while True:  # wait until no request came for delay_s
                self._wanted.clear()
                time.sleep(self.delay_s)
                if not self._wanted.is_set():
                    break
            try:
                self.trim_now()
            except Exception:  # noqa: BLE001 - never let housekeeping kill its thread
                log.exception("heap trim failed")
