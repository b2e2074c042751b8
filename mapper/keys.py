"""The voxel key layout: how a voxel's integer coordinates (x, y, z) pack into the sorted store.

y and z are 16-bit unsigned offsets packed into one uint32 `yz` (+-32768 voxels = +-655 m at
2 cm); x is an int32 slab coordinate; `sort_keys` packs all three into one int64 that orders
voxels by (x, y, z), the store's sort order. Its own module so that the store, the frame
kernels, queries, persistence and the service's validation share one definition without
importing each other.
"""
from __future__ import annotations

import numpy as np

YZ_BITS = 16
YZ_OFFSET = 1 << (YZ_BITS - 1)  # y, z stored as unsigned offsets
COORD_MIN, COORD_MAX = -YZ_OFFSET, YZ_OFFSET - 1


def encode_yz(y: np.ndarray, z: np.ndarray) -> np.ndarray:
    return ((y.astype(np.int64) + YZ_OFFSET) << YZ_BITS | (z.astype(np.int64) + YZ_OFFSET)).astype(np.uint32)


def decode_yz(yz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    yz = yz.astype(np.int64)
    return (yz >> YZ_BITS) - YZ_OFFSET, (yz & ((1 << YZ_BITS) - 1)) - YZ_OFFSET


X_OFFSET = 1 << 30
# The map's extent: voxel indices i with -EXTENT_VOXELS[a] <= i < EXTENT_VOXELS[a] on axis a
# (x, y, z), i.e. |coordinate| < EXTENT_VOXELS[a] x voxel size. y and z are 16-bit in the
# store (COORD_MIN..COORD_MAX); x is int32 there (+-X_OFFSET), but a point's voxel is computed
# in float32, which still resolves half a voxel only up to 2^22 voxels (84 km at 2 cm).
EXTENT_VOXELS = (1 << 22, COORD_MAX, COORD_MAX)


def sort_keys(xyz: np.ndarray) -> np.ndarray:
    """Packed int64 key ordering voxels by (x, y, z); used to sort a frame's voxels."""
    x = xyz[:, 0].astype(np.int64) + X_OFFSET
    return (x << 32) | encode_yz(xyz[:, 1], xyz[:, 2]).astype(np.int64)


def keys_to_coords(keys: np.ndarray) -> np.ndarray:
    """Inverse of sort_keys: int32 [N,3]."""
    keys = np.asarray(keys, np.int64)
    y, z = decode_yz(keys & 0xFFFFFFFF)
    return np.stack([(keys >> 32) - X_OFFSET, y, z], axis=1).astype(np.int32)
