"""Build step: compile every mapper kernel into a folder that images and wheels ship
(`python -m matmap.mapper.build_kernel_cache DIR`); mapper/kernel_cache.py seeds a fresh
NUMBA_CACHE_DIR from it at run time. Nothing at run time imports this module.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

from matmap.mapper.kernel_cache import SEED_ENV


def build(directory: Path) -> dict:
    """Compile every kernel into `directory` (a fresh process: NUMBA_CACHE_DIR is read at import)."""
    directory.mkdir(parents=True, exist_ok=True)
    os.environ["NUMBA_CACHE_DIR"] = str(directory)
    os.environ.pop(SEED_ENV, None)
    if "numba" in sys.modules:
        import numba
        numba.config.CACHE_DIR = str(directory)
    from matmap.mapper.voxel_map import warm_up_kernels  # after NUMBA_CACHE_DIR is set

    seconds = warm_up_kernels()
    files = sorted(p for p in directory.rglob("*") if p.is_file())
    return {"dir": str(directory), "compile_s": round(seconds, 2), "files": len(files),
            "bytes": sum(p.stat().st_size for p in files)}


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: python -m matmap.mapper.build_kernel_cache DIR", file=sys.stderr)
        return 2
    report = build(Path(argv[0]))
    if not report["files"]:
        print(f"no cache files written to {report['dir']}", file=sys.stderr)
        return 1
    print(f"mapper kernel cache: {report['files']} files, {report['bytes'] / 1e6:.1f} MB in {report['dir']} "
          f"(compiled in {report['compile_s']} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
