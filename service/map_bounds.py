"""Where the map is: the axis-aligned box of every voxel, for MapStatistics.bounds (GetSession).

Why: a first box query in the wrong place returns 0 voxels; the bounds say where to look.
The box spans the outer faces of the extreme voxels (voxel (i, j, k) covers [i, i+1) *
voxel_size_m on each axis, centre (i + 0.5) * voxel_size_m), so it contains every voxel centre
an export lists. An empty map leaves `bounds` unset (HasField false).
"""
from __future__ import annotations

import numpy as np

from matmap.v1 import types_pb2


def bounds(voxel_map) -> tuple[np.ndarray, np.ndarray] | None:
    """(min corner, max corner) in metres, float64, or None for an empty map."""
    if len(voxel_map) == 0:
        return None
    coords = np.asarray(voxel_map.store.coords(), np.int64)
    size = float(voxel_map.voxel_size_m)
    return coords.min(axis=0) * size, (coords.max(axis=0) + 1) * size


def fill(stats, voxel_map) -> None:
    """Set stats.bounds (caller holds the session lock)."""
    box = bounds(voxel_map)
    if box is None:
        stats.ClearField("bounds")
        return
    lo, hi = box
    stats.bounds.min.CopyFrom(types_pb2.Vector3(x=lo[0], y=lo[1], z=lo[2]))
    stats.bounds.max.CopyFrom(types_pb2.Vector3(x=hi[0], y=hi[1], z=hi[2]))
