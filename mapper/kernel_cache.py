"""A shipped cache of the compiled mapper kernels (mapper/kernels.py), so a new container loads
them in about a second instead of compiling them for 36-52 s.

Build step (Dockerfile, Makefile): `python -m matmap.mapper.build_kernel_cache DIR` compiles every
kernel into DIR (a module of its own: it imports the kernels, which import this one). Run time: with MATMAP_NUMBA_CACHE_SEED=DIR, importing the mapper's kernels copies DIR
into NUMBA_CACHE_DIR when that has no index yet (the image's /tmp is empty at each start and the
root filesystem may be read-only, so the cache cannot be used in place: numba writes next to it).

numba keys each cached kernel by its source file (path, mtime, size) and by the CPU it was compiled
for (name and features). The image builds and runs the same installed file; set NUMBA_CPU_NAME
at build and run time (the image sets `generic`) to make the cache valid on any x86-64 host.
A miss is never wrong: numba then compiles, as without a cache.
"""
from __future__ import annotations

import os
from pathlib import Path

from matmap.mapper.cache_seed import SEED_ENV, seed  # noqa: F401 (the run-time half, stdlib only)


def cached() -> bool:
    """Whether numba's cache (NUMBA_CACHE_DIR, else the in-tree __pycache__) holds compiled
    mapper kernels, i.e. whether the warm-up will load rather than compile. Imports nothing."""
    where = [Path(os.environ["NUMBA_CACHE_DIR"])] if os.environ.get("NUMBA_CACHE_DIR") else []
    where.append(Path(__file__).resolve().parent / "__pycache__")
    if os.environ.get(SEED_ENV):
        where.append(Path(os.environ[SEED_ENV]))
    return any(d.is_dir() and any(d.rglob("kernels.*.nbi")) for d in where)
