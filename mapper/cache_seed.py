"""Seeding numba's cache from the one shipped in the image (the run-time half of
mapper.kernel_cache, stdlib only): mapper.numba_env calls `seed` before any kernel is defined,
and it imports nothing of the mapper, so the build tool (kernel_cache, which compiles the
kernels) and the kernels do not import each other in a circle.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

SEED_ENV = "MATMAP_NUMBA_CACHE_SEED"


def _has_index(directory: Path) -> bool:
    return directory.is_dir() and any(directory.rglob("*.nbi"))


def seed(cache_dir: str | None, environ=os.environ) -> int:
    """Copy the shipped cache into `cache_dir` unless it already holds one; returns files copied."""
    source = environ.get(SEED_ENV, "").strip()
    if not source or not cache_dir:
        return 0
    src, dst = Path(source), Path(cache_dir)
    if not _has_index(src) or _has_index(dst):
        return 0
    try:
        shutil.copytree(src, dst, dirs_exist_ok=True)
    except OSError:  # an unwritable cache dir: numba reports it when it compiles
        return 0
    return sum(1 for p in dst.rglob("*") if p.is_file())
