"""A shipped cache of the compiled mapper kernels (mapper/kernels.py), so a new container loads
them in about a second instead of compiling them for 36-52 s.

Build step (Dockerfile, Makefile): `python -m matmap.mapper.kernel_cache build DIR` compiles every
kernel into DIR. Run time: with MATMAP_NUMBA_CACHE_SEED=DIR, importing the mapper's kernels copies DIR
into NUMBA_CACHE_DIR when that has no index yet (the image's /tmp is empty at each start and the
root filesystem may be read-only, so the cache cannot be used in place: numba writes next to it).

numba keys each cached kernel by its source file (path, mtime, size) and by the CPU it was compiled
for (name and features). The image builds and runs the same installed file; set NUMBA_CPU_NAME
at build and run time (the image sets `generic`) to make the cache valid on any x86-64 host.
A miss is never wrong: numba then compiles, as without a cache.
"""
from __future__ import annotations

import os
import shutil
import sys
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


def cached() -> bool:
    """Whether numba's cache (NUMBA_CACHE_DIR, else the in-tree __pycache__) holds compiled
    mapper kernels, i.e. whether the warm-up will load rather than compile. Imports nothing."""
    where = [Path(os.environ["NUMBA_CACHE_DIR"])] if os.environ.get("NUMBA_CACHE_DIR") else []
    where.append(Path(__file__).resolve().parent / "__pycache__")
    if os.environ.get(SEED_ENV):
        where.append(Path(os.environ[SEED_ENV]))
    return any(d.is_dir() and any(d.rglob("kernels.*.nbi")) for d in where)


def build(directory: Path) -> dict:
    """Compile every kernel into `directory` (a fresh process: NUMBA_CACHE_DIR is read at import)."""
    directory.mkdir(parents=True, exist_ok=True)
    os.environ["NUMBA_CACHE_DIR"] = str(directory)
    os.environ.pop(SEED_ENV, None)
    if "numba" in sys.modules:
        import numba
        numba.config.CACHE_DIR = str(directory)
    try:  # where warm-up lives moved with the mapper's module split
        from matmap.mapper.voxel_map import warm_up_kernels
    except ImportError:
        from matmap.mapper.kernels import warm_up as warm_up_kernels

    seconds = warm_up_kernels()
    files = sorted(p for p in directory.rglob("*") if p.is_file())
    return {"dir": str(directory), "compile_s": round(seconds, 2), "files": len(files),
            "bytes": sum(p.stat().st_size for p in files)}


def main(argv: list[str]) -> int:
    if len(argv) != 2 or argv[0] != "build":
        print("usage: python -m matmap.mapper.kernel_cache build DIR", file=sys.stderr)
        return 2
    report = build(Path(argv[1]))
    if not report["files"]:
        print(f"no cache files written to {report['dir']}", file=sys.stderr)
        return 1
    print(f"mapper kernel cache: {report['files']} files, {report['bytes'] / 1e6:.1f} MB in {report['dir']} "
          f"(compiled in {report['compile_s']} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
