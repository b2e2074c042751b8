"""numba's process-wide settings, applied before any matmap kernel is defined: OpenMP's wait
policy, the threading layer order, and a cache folder for read-only installs. Imported by every
module that defines compiled functions (mapper.kernels, mapper.store_merge), so each gets the
same settings whichever is imported first.
"""
from __future__ import annotations

import os

import numba

from matmap.mapper import cache_seed

# libgomp's default wait policy spins, then sleeps in a way that cost a lot per parallel pass
# on a shared machine (docs/mapper.md, "Measured"); PASSIVE threads sleep at once. Read when
# libgomp loads (numba's first parallel launch).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
if "NUMBA_THREADING_LAYER" not in os.environ:
    # OpenMP first: Open3D ships an older TBB that numba refuses (with a warning) when it
    # tries TBB first; 'workqueue' remains the fallback
    numba.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]

if not numba.config.CACHE_DIR and not os.access(os.path.dirname(os.path.abspath(__file__)), os.W_OK):
    # read-only install (a container image): numba would try ~/.cache next and, when that is
    # not writable either, refuse to define cache=True functions at all
    import tempfile
    numba.config.CACHE_DIR = os.path.join(tempfile.gettempdir(), "matmap-numba-cache")

# a new container: start from the kernel cache shipped in the image (mapper/kernel_cache.py)
cache_seed.seed(numba.config.CACHE_DIR)
