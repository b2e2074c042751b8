"""Sparse voxel storage: arrays sorted by voxel key, indexed by x slabs (CSR over x).

Why this layout: a hash map costs 16-40 bytes per entry before any payload, which breaks the
32-bytes-per-voxel budget for 23 classes. Here the only per-voxel key is a uint32 packing
(y, z) (16 bits each, +-32768 voxels = +-655 m at 2 cm); x lives once per slab in a small
table (`slab_x`, `slab_start`). Voxels are kept sorted by (x, y, z), so

- lookup of a batch of keys is one np.searchsorted per touched x slab;
- a box query is a contiguous index range per slab (y range -> yz range), no scan;
- insertion is a sorted merge (np.insert, O(M) memcpy per frame), deletion a compress.

Per voxel: yz uint32 (4 B) + log-probabilities [C] (uint8 quantised: C bytes, or float32
for the reference map) + colour uint8 [3] + observation count uint8 (1 B, saturating at 255)
= 31 bytes for C = 23 with uint8 storage (plus 12 B per x slab).
"""
from __future__ import annotations

import numpy as np

YZ_BITS = 16
YZ_OFFSET = 1 << (YZ_BITS - 1)  # y, z stored as unsigned offsets
COORD_MIN, COORD_MAX = -YZ_OFFSET, YZ_OFFSET - 1
COUNT_MAX = np.iinfo(np.uint8).max  # observation counts saturate at 255


def encode_yz(y: np.ndarray, z: np.ndarray) -> np.ndarray:
    return ((y.astype(np.int64) + YZ_OFFSET) << YZ_BITS | (z.astype(np.int64) + YZ_OFFSET)).astype(np.uint32)


def decode_yz(yz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    yz = yz.astype(np.int64)
    return (yz >> YZ_BITS) - YZ_OFFSET, (yz & ((1 << YZ_BITS) - 1)) - YZ_OFFSET


def sort_keys(xyz: np.ndarray) -> np.ndarray:
    """Packed int64 key ordering voxels by (x, y, z); used to sort a frame's voxels."""
    x = xyz[:, 0].astype(np.int64) + (1 << 30)
    return (x << 32) | encode_yz(xyz[:, 1], xyz[:, 2]).astype(np.int64)


class VoxelStore:
    """Sorted sparse voxel arrays. All methods take/return int32 voxel coordinates [N,3]."""

    def __init__(self, num_classes: int, log_dtype=np.uint8) -> None:
        self.num_classes = int(num_classes)
        self.log_dtype = np.dtype(log_dtype)
        self.slab_x = np.zeros(0, np.int32)       # [S] sorted unique x
        self.slab_start = np.zeros(1, np.int64)   # [S+1] voxel index where each slab starts
        self.yz = np.zeros(0, np.uint32)          # [M] sorted within each slab
        self.logp = np.zeros((0, self.num_classes), self.log_dtype)
        self.color = np.zeros((0, 3), np.uint8)
        self.count = np.zeros(0, np.uint8)

    def __len__(self) -> int:
        return int(self.yz.size)

    @property
    def nbytes(self) -> int:
        return int(sum(a.nbytes for a in (self.slab_x, self.slab_start, self.yz, self.logp,
                                          self.color, self.count)))

    @staticmethod
    def check_range(xyz: np.ndarray) -> None:
        if xyz.size and (xyz[:, 1:].min() < COORD_MIN or xyz[:, 1:].max() > COORD_MAX):
            raise ValueError(f"voxel y/z coordinates must lie in [{COORD_MIN}, {COORD_MAX}] "
                             f"(+-{YZ_OFFSET} voxels from the origin); a point is too far away")

    def find(self, xyz_sorted: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Look up voxels sorted by sort_keys. Returns (index int64 [N] or -1, insert_pos int64 [N])."""
        n = xyz_sorted.shape[0]
        index = np.full(n, -1, np.int64)
        pos = np.zeros(n, np.int64)
        if n == 0:
            return index, pos
        x = xyz_sorted[:, 0]
        qyz = encode_yz(xyz_sorted[:, 1], xyz_sorted[:, 2])
        bounds = np.flatnonzero(np.diff(x)) + 1
        group_start = np.r_[0, bounds]
        group_end = np.r_[bounds, n]
        slab = np.searchsorted(self.slab_x, x[group_start])
        num_slabs = self.slab_x.size
        for g0, g1, s in zip(group_start.tolist(), group_end.tolist(), slab.tolist()):
            lo = int(self.slab_start[s])
            if s < num_slabs and self.slab_x[s] == x[g0]:
                hi = int(self.slab_start[s + 1])
                seg = self.yz[lo:hi]
                p = np.searchsorted(seg, qyz[g0:g1])
                hit = p < (hi - lo)
                hit[hit] = seg[p[hit]] == qyz[g0:g1][hit]
                pos[g0:g1] = lo + p
                index[g0:g1][hit] = (lo + p)[hit]
            else:
                pos[g0:g1] = lo
        return index, pos

    def insert(self, xyz_sorted: np.ndarray, pos: np.ndarray, logp: np.ndarray, color: np.ndarray,
               count: np.ndarray) -> None:
        """Insert new voxels (sorted, absent) at positions from find()."""
        if xyz_sorted.shape[0] == 0:
            return
        self.check_range(xyz_sorted)
        # slab table: old counts per slab plus new voxels per x
        old_counts = np.diff(self.slab_start)
        new_x, new_counts = np.unique(xyz_sorted[:, 0], return_counts=True)
        all_x = np.union1d(self.slab_x, new_x).astype(np.int32)
        counts = np.zeros(all_x.size, np.int64)
        counts[np.searchsorted(all_x, self.slab_x)] += old_counts
        counts[np.searchsorted(all_x, new_x)] += new_counts
        self.yz = np.insert(self.yz, pos, encode_yz(xyz_sorted[:, 1], xyz_sorted[:, 2]))
        self.logp = np.insert(self.logp, pos, logp.astype(self.log_dtype, copy=False), axis=0)
        self.color = np.insert(self.color, pos, color, axis=0)
        self.count = np.insert(self.count, pos, count.astype(np.uint8), axis=0)
        self.slab_x = all_x
        self.slab_start = np.r_[0, np.cumsum(counts)].astype(np.int64)

    def keep(self, mask: np.ndarray) -> int:
        """Delete voxels where mask is False; returns how many were removed."""
        removed = int(mask.size - np.count_nonzero(mask))
        if removed == 0:
            return 0
        slab_of = np.repeat(np.arange(self.slab_x.size), np.diff(self.slab_start))
        counts = np.bincount(slab_of[mask], minlength=self.slab_x.size)
        nonempty = counts > 0
        self.slab_x = self.slab_x[nonempty]
        self.slab_start = np.r_[0, np.cumsum(counts[nonempty])].astype(np.int64)
        self.yz, self.logp = self.yz[mask], self.logp[mask]
        self.color, self.count = self.color[mask], self.count[mask]
        return removed

    def slab_of(self, index: np.ndarray) -> np.ndarray:
        return np.searchsorted(self.slab_start, index, side="right") - 1

    def coords(self, index: np.ndarray | None = None) -> np.ndarray:
        """int32 voxel coordinates [K,3] of the given voxel indices (all if None)."""
        if index is None:
            x = np.repeat(self.slab_x, np.diff(self.slab_start))
            yz = self.yz
        else:
            index = np.asarray(index, np.int64)
            x = self.slab_x[self.slab_of(index)]
            yz = self.yz[index]
        y, z = decode_yz(yz)
        return np.stack([x.astype(np.int64), y, z], axis=1).astype(np.int32)

    def box_indices(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Indices (int64, sorted) of voxels with lo <= (x, y, z) <= hi (inclusive int bounds)."""
        lo = np.asarray(lo, np.int64)
        hi = np.asarray(hi, np.int64)
        if np.any(lo > hi) or self.yz.size == 0:
            return np.zeros(0, np.int64)
        s0 = int(np.searchsorted(self.slab_x, lo[0], side="left"))
        s1 = int(np.searchsorted(self.slab_x, hi[0], side="right"))
        if s0 >= s1:
            return np.zeros(0, np.int64)
        ylo, yhi = max(lo[1], COORD_MIN), min(hi[1], COORD_MAX)
        zlo, zhi = max(lo[2], COORD_MIN), min(hi[2], COORD_MAX)
        if ylo > yhi or zlo > zhi:
            return np.zeros(0, np.int64)
        key_lo = int(encode_yz(np.array([ylo]), np.array([COORD_MIN]))[0])
        key_hi = int(encode_yz(np.array([yhi]), np.array([COORD_MAX]))[0])
        starts = self.slab_start[s0:s1]
        ends = self.slab_start[s0 + 1:s1 + 1]
        # y range is a contiguous yz range inside each slab (sorted by (y, z))
        pieces = []
        for a, b in zip(starts.tolist(), ends.tolist()):
            seg = self.yz[a:b]
            i0 = a + int(np.searchsorted(seg, key_lo, side="left"))
            i1 = a + int(np.searchsorted(seg, key_hi, side="right"))
            if i1 > i0:
                pieces.append((i0, i1))
        if not pieces:
            return np.zeros(0, np.int64)
        idx = np.concatenate([np.arange(a, b, dtype=np.int64) for a, b in pieces])
        z = (self.yz[idx].astype(np.int64) & ((1 << YZ_BITS) - 1)) - YZ_OFFSET
        return idx[(z >= zlo) & (z <= zhi)]
