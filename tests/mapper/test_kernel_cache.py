"""The shipped mapper-kernel cache (mapper/kernel_cache.py): seeding a fresh cache dir, and a
seeded start loads every kernel instead of compiling (no new cache entries are written)."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from matmap.mapper import kernel_cache


def _fake_cache(root: Path) -> Path:
    sub = root / "mapper_abc"
    sub.mkdir(parents=True)
    (sub / "kernels._f-1.py311.nbi").write_bytes(b"index")
    (sub / "kernels._f-1.py311.1.nbc").write_bytes(b"code")
    return root


def test_seed_copies_into_an_empty_cache_dir_only(tmp_path):
    seed = _fake_cache(tmp_path / "seed")
    dst = tmp_path / "cache"
    assert kernel_cache.seed(str(dst), {}) == 0 and not dst.exists()  # no MATMAP_NUMBA_CACHE_SEED
    env = {kernel_cache.SEED_ENV: str(seed)}
    assert kernel_cache.seed(str(dst), env) == 2
    assert (dst / "mapper_abc" / "kernels._f-1.py311.1.nbc").read_bytes() == b"code"
    (dst / "mapper_abc" / "kernels._f-1.py311.1.nbc").write_bytes(b"newer")
    assert kernel_cache.seed(str(dst), env) == 0  # a cache already there is kept
    assert (dst / "mapper_abc" / "kernels._f-1.py311.1.nbc").read_bytes() == b"newer"
    assert kernel_cache.seed(str(tmp_path / "other"), {kernel_cache.SEED_ENV: str(tmp_path / "missing")}) == 0


def test_cached_reports_whether_kernels_are_compiled(tmp_path, monkeypatch):
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "empty"))
    monkeypatch.delenv(kernel_cache.SEED_ENV, raising=False)
    monkeypatch.setattr(kernel_cache, "__file__", str(tmp_path / "pkg" / "kernel_cache.py"))
    assert not kernel_cache.cached()
    _fake_cache(tmp_path / "empty")
    (tmp_path / "empty" / "mapper_abc" / "kernels._f-1.py311.nbi").rename(
        tmp_path / "empty" / "mapper_abc" / "kernels._g-2.py311.nbi")
    assert kernel_cache.cached()


def _files(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()}


@pytest.mark.slow
def test_a_seeded_fresh_cache_dir_loads_every_kernel_without_compiling(tmp_path):
    """What the image does: build once, then each start copies the seed into an empty dir."""
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", kernel_cache.SEED_ENV)}
    seed = tmp_path / "seed"
    subprocess.run([sys.executable, "-m", "matmap.mapper.build_kernel_cache", str(seed)], env=env,
                   check=True, timeout=900, capture_output=True)
    built = _files(seed)
    assert len([f for f in built if f.endswith(".nbi")]) >= 8
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    code = ("import time; t = time.perf_counter(); from matmap.mapper.voxel_map import warm_up_kernels; "
            "warm_up_kernels(); print(time.perf_counter() - t)")
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", code], check=True, timeout=600, capture_output=True, text=True,
                         env=dict(env, NUMBA_CACHE_DIR=str(fresh), **{kernel_cache.SEED_ENV: str(seed)}))
    seeded_s = time.perf_counter() - t0
    # every index and code file is the seed's, none rewritten: nothing was compiled
    assert _files(fresh).keys() == built.keys()
    assert all((fresh / f).read_bytes() == (seed / f).read_bytes() for f in built)
    assert float(out.stdout.split()[-1]) < 30 and seeded_s < 60  # vs 36-90 s to compile here
