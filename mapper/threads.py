"""CPU counting and the mapper's thread policy (one copy for the whole project).

`usable_cpus()`: the CPUs this process may really use, min(affinity mask, cgroup v2/v1 CPU
quota). onnxruntime and numba size their pools from the host's cores and ignore container
quotas, which oversubscribes a pod limited to 2 CPUs on a 64-core node. The service
(service.config.usable_cpus, onnxruntime threads), the mapper kernels and the tools use it.

`mapper_threads()`: threads for the frame kernels; `ThreadChooser` / `AUTO_THREADS`: 1 or all
of them per frame geometry, whichever has measured faster (docs/mapper.md, "Threads").
"""
from __future__ import annotations

import math
import os
import threading
from functools import lru_cache

THREADS_ENV = "MATMAP_MAPPER_THREADS"


def read_cpu_quota(root: str = "/sys/fs/cgroup") -> int | None:
    """CPUs allowed by the cgroup CPU quota under root (v2 cpu.max or v1 cfs_quota_us /
    cfs_period_us), rounded up; None when there is no quota. A container limited to 2 CPUs
    may still have every host core in its affinity mask."""
    try:
        quota, period = open(f"{root}/cpu.max").read().split()[:2]
        if quota == "max":
            return None
        return max(1, math.ceil(int(quota) / int(period)))
    except (OSError, ValueError):
        pass
    try:
        quota = int(open(f"{root}/cpu/cpu.cfs_quota_us").read())
        period = int(open(f"{root}/cpu/cpu.cfs_period_us").read())
        return max(1, math.ceil(quota / period)) if quota > 0 and period > 0 else None
    except (OSError, ValueError):
        return None


@lru_cache(maxsize=1)
def cpu_quota() -> int | None:
    """read_cpu_quota() of this process's cgroup, read once per process."""
    return read_cpu_quota()


def affinity_cpus() -> int:
    """CPUs in this process's affinity mask (os.cpu_count() where there is none)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def usable_cpus() -> int:
    """CPUs this process may really use: min(affinity mask, cgroup CPU quota), at least 1."""
    cpus = affinity_cpus()
    quota = cpu_quota()
    if quota is not None:
        cpus = min(cpus, quota)
    return max(1, cpus)


def mapper_threads(requested: int | None = None) -> int:
    """Threads for the kernels: requested, else $MATMAP_MAPPER_THREADS, else usable_cpus();
    capped at numba's pool size (NUMBA_NUM_THREADS)."""
    n = requested
    if n is None:
        env = os.environ.get(THREADS_ENV, "").strip()
        if env:
            try:
                n = int(env)
            except ValueError:
                raise ValueError(f"{THREADS_ENV} must be a positive integer, got {env!r}") from None
    if n is None:
        n = usable_cpus()
    if int(n) != n or n < 1:
        raise ValueError(f"mapper threads must be a positive integer, got {n!r}")
    import numba  # only here: CPU counting itself needs no JIT
    return int(min(int(n), numba.config.NUMBA_NUM_THREADS))


class ThreadChooser:
    """Picks 1 or `most` threads per frame geometry from measured frame times.

    Why: numba schedules prange statically and every frame has several parallel passes, so when
    another process holds the second core each pass waits for the slower thread (measured in
    docs/mapper.md, "Threads"). The thread count never changes the result
    (tests/mapper/test_compiled_integrate.py), so it is chosen for speed: an exponential moving
    average of the frame time per (geometry, threads), the faster one used, the other
    re-measured every `probe_every` frames."""

    def __init__(self, probe_every: int = 8, alpha: float = 0.5) -> None:
        self.probe_every = int(probe_every)
        self.alpha = float(alpha)
        self._avg: dict[tuple, float] = {}
        self._frames: dict[tuple, int] = {}
        self._lock = threading.Lock()

    def pick(self, key: tuple, most: int) -> int:
        if most <= 1:
            return 1
        with self._lock:
            n = self._frames.get(key, 0)
            self._frames[key] = n + 1
            t1, tn = self._avg.get(key + (1,)), self._avg.get(key + (most,))
        if tn is None:
            return most
        if t1 is None:
            return 1
        best, other = (1, most) if t1 < tn else (most, 1)
        return other if n % self.probe_every == self.probe_every - 1 else best

    def record(self, key: tuple, threads: int, seconds: float) -> None:
        with self._lock:
            k = key + (threads,)
            old = self._avg.get(k)
            self._avg[k] = seconds if old is None else old + self.alpha * (seconds - old)


AUTO_THREADS = ThreadChooser()
