"""Sparse voxel storage: arrays sorted by voxel key, indexed by x slabs (CSR over x).

Why this layout: a hash map costs 16-40 bytes per entry before any payload, which breaks the
32-bytes-per-voxel budget for 23 classes. Here the only per-voxel key is a uint32 packing
(y, z) (16 bits each, +-32768 voxels = +-655 m at 2 cm); x lives once per slab in a small
table (`slab_x`, `slab_start`). Voxels are kept sorted by (x, y, z), so

- lookup of a batch of keys is one np.searchsorted per touched x slab;
- a box query is a contiguous index range per slab (y range -> yz range), no scan;
- insertion is a sorted merge (block copies, O(M) memcpy per frame: mapper.store_merge), deletion
  a compress.

Per voxel: yz uint32 (4 B) + log-probabilities [C] (uint8 quantised: C bytes, or float32
for the reference map) + colour uint8 [3] + observation count uint8 (1 B, saturating at 255)
= 31 bytes for C = 23 with uint8 storage (plus 12 B per x slab).
"""
from __future__ import annotations

import numpy as np

from matmap.mapper.errors import OutOfRangeError
from matmap.mapper.keys import COORD_MAX, COORD_MIN, YZ_BITS, YZ_OFFSET, decode_yz, encode_yz, sort_keys
from matmap.mapper.store_merge import insert_rows

BLOCK_SHIFT = 3  # 8x8x8-voxel blocks, for MapStats.blocks
COUNT_MAX = np.iinfo(np.uint8).max  # observation counts saturate at 255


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
        # occupied 8^3 blocks, kept incrementally so stats() is O(1): sorted keys + voxel counts
        self.block_keys = np.zeros(0, np.int64)
        self.block_count = np.zeros(0, np.uint16)

    def __len__(self) -> int:
        return int(self.yz.size)

    def copy(self) -> "VoxelStore":
        """A deep copy (every array copied)."""
        clone = VoxelStore.__new__(VoxelStore)
        clone.__dict__.update({k: v.copy() if isinstance(v, np.ndarray) else v for k, v in vars(self).items()})
        return clone

    @property
    def nbytes(self) -> int:
        return int(sum(a.nbytes for a in (self.slab_x, self.slab_start, self.yz, self.logp,
                                          self.color, self.count, self.block_keys, self.block_count)))

    @staticmethod
    def block_key(xyz: np.ndarray) -> np.ndarray:
        return sort_keys((np.asarray(xyz, np.int32) >> BLOCK_SHIFT).astype(np.int32))

    def _add_blocks(self, xyz: np.ndarray, sign: int) -> None:
        if xyz.shape[0] == 0:
            return
        keys, counts = np.unique(self.block_key(xyz), return_counts=True)
        pos = np.searchsorted(self.block_keys, keys)
        have = pos < self.block_keys.size
        have[have] = self.block_keys[pos[have]] == keys[have]
        if sign > 0:
            self.block_count[pos[have]] += counts[have].astype(np.uint16)
            new = ~have
            self.block_keys = insert_rows(self.block_keys, pos[new], keys[new])
            self.block_count = insert_rows(self.block_count, pos[new], counts[new].astype(np.uint16))
        else:
            if not have.all():
                raise AssertionError("block table out of sync with the voxels")
            self.block_count[pos] -= counts.astype(np.uint16)
            alive = self.block_count > 0
            self.block_keys, self.block_count = self.block_keys[alive], self.block_count[alive]

    def rebuild_blocks(self) -> None:
        """Recompute the block table from the voxels (after loading a snapshot)."""
        self.block_keys = np.zeros(0, np.int64)
        self.block_count = np.zeros(0, np.uint16)
        self._add_blocks(self.coords(), +1)

    @staticmethod
    def check_range(xyz: np.ndarray) -> None:
        if xyz.size and (xyz[:, 1:].min() < COORD_MIN or xyz[:, 1:].max() > COORD_MAX):
            raise OutOfRangeError(f"voxel y/z coordinates must lie in [{COORD_MIN}, {COORD_MAX}] "
                             f"(+-{YZ_OFFSET} voxels from the origin); a point is too far away")

    def find(self, xyz_sorted: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Look up voxels sorted by sort_keys. Returns (index int64 [N] or -1, insert_pos int64 [N])."""
        n = xyz_sorted.shape[0]
        if n == 0 or self.yz.size == 0:
            return np.full(n, -1, np.int64), np.zeros(n, np.int64)
        x = xyz_sorted[:, 0]
        qyz = encode_yz(xyz_sorted[:, 1], xyz_sorted[:, 2]).astype(np.int64)
        s = np.searchsorted(self.slab_x, x)                  # slab of each query (or where it would go)
        num_slabs = self.slab_x.size
        present = s < num_slabs
        present[present] = self.slab_x[s[present]] == x[present]
        s_lo, s_hi = int(s[0]), min(int(s[-1]), num_slabs - 1)  # queries are sorted by x
        if s_lo > s_hi:                                       # all beyond the last slab
            return np.full(n, -1, np.int64), np.full(n, self.yz.size, np.int64)
        a, b = int(self.slab_start[s_lo]), int(self.slab_start[s_hi + 1])
        # (slab rank << 32 | yz) is sorted over [a, b): one searchsorted for every query
        combined = np.repeat(np.arange(s_hi - s_lo + 1, dtype=np.int64) << 32,
                             np.diff(self.slab_start[s_lo:s_hi + 2]))
        combined |= self.yz[a:b]
        q = (s - s_lo).astype(np.int64) << 32
        q[present] |= qyz[present]                            # absent x: first position of slab s
        p = np.searchsorted(combined, q)
        hit = present & (p < combined.size)
        hit[hit] = combined[p[hit]] == q[hit]
        pos = a + p
        return np.where(hit, pos, -1), pos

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
        self.yz = insert_rows(self.yz, pos, encode_yz(xyz_sorted[:, 1], xyz_sorted[:, 2]))
        self.logp = insert_rows(self.logp, pos, logp)
        self.color = insert_rows(self.color, pos, color)
        self.count = insert_rows(self.count, pos, count)
        self.slab_x = all_x
        self.slab_start = np.r_[0, np.cumsum(counts)].astype(np.int64)
        self._add_blocks(xyz_sorted, +1)

    def keep(self, mask: np.ndarray) -> int:
        """Delete voxels where mask is False; returns how many were removed."""
        removed = int(mask.size - np.count_nonzero(mask))
        if removed == 0:
            return 0
        self._add_blocks(self.coords(np.flatnonzero(~mask)), -1)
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
        a, b = int(self.slab_start[s0]), int(self.slab_start[s1])
        counts = np.diff(self.slab_start[s0:s1 + 1])
        ns = s1 - s0
        # one searchsorted for all slabs: (slab rank << 32 | yz) is sorted over [a, b)
        rank = np.arange(ns, dtype=np.int64) << 32
        combined = np.repeat(rank, counts)
        combined |= self.yz[a:b]
        i0 = np.searchsorted(combined, rank | key_lo, side="left")
        i1 = np.searchsorted(combined, rank | key_hi, side="right")
        lens = i1 - i0
        total = int(lens.sum())
        if total == 0:
            return np.zeros(0, np.int64)
        # concatenate the ranges [i0, i1) without a Python loop
        starts = np.repeat(i0 - np.r_[0, np.cumsum(lens)[:-1]], lens)
        idx = a + starts + np.arange(total, dtype=np.int64)
        z = (self.yz[idx].astype(np.int64) & ((1 << YZ_BITS) - 1)) - YZ_OFFSET
        return idx[(z >= zlo) & (z <= zhi)]
