"""The store's sorted merge: new rows inserted at sorted positions as compiled block copies.

Beside the store (mapper.voxel_store.VoxelStore.insert uses it) and apart from the frame
kernels, so a store loads and merges without compiling mapper.kernels. A 1 M-voxel store
merges in a few ms instead of np.insert's tens (docs/mapper.md).
"""
from __future__ import annotations

import numpy as np
from numba import njit

from matmap.mapper import numba_env  # noqa: F401 (numba configured before the function is defined)


@njit(cache=True)
def _merge_rows(old, pos, new):
    """np.insert(old, pos, new, axis=0) for byte rows (uint8 [M,B], [n,B]) and nondecreasing
    positions int64 [n], as block copies: one specialisation serves every store array (they
    are viewed as bytes), much faster than np.insert (docs/mapper.md, "Measured")."""
    m, b = old.shape
    n = new.shape[0]
    out = np.empty((m + n, b), np.uint8)
    i = 0
    for j in range(n):
        p = pos[j]
        if p > i:
            out[i + j:p + j] = old[i:p]
            i = p
        out[p + j] = new[j]
    out[i + n:] = old[i:]
    return out


def insert_rows(old: np.ndarray, pos: np.ndarray, new: np.ndarray) -> np.ndarray:
    """np.insert(old, pos, new, axis=0) for sorted positions (VoxelStore.insert), any dtype."""
    new = np.ascontiguousarray(new, dtype=old.dtype)
    if new.shape[0] == 0:
        return old
    if old.shape[0] == 0:
        return new.copy()
    row_bytes = old.dtype.itemsize * int(np.prod(old.shape[1:], dtype=np.int64))
    merged = _merge_rows(np.ascontiguousarray(old).view(np.uint8).reshape(old.shape[0], row_bytes),
                         np.ascontiguousarray(pos, dtype=np.int64),
                         new.view(np.uint8).reshape(new.shape[0], row_bytes))
    return merged.view(old.dtype).reshape((old.shape[0] + new.shape[0],) + old.shape[1:])
