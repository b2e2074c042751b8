"""MapStatistics.bounds (GetSession) from SemanticVoxelMap.bounds(): where the map is.

Why: a first box query in the wrong place returns 0 voxels; the bounds say where to look.
An empty map leaves `bounds` unset (HasField false).
"""
from __future__ import annotations

from matmap.v1 import types_pb2


def fill(stats, voxel_map) -> None:
    """Set stats.bounds (caller holds the session lock)."""
    box = voxel_map.bounds()
    if box is None:
        stats.ClearField("bounds")
        return
    lo, hi = box
    stats.bounds.min.CopyFrom(types_pb2.Vector3(x=lo[0], y=lo[1], z=lo[2]))
    stats.bounds.max.CopyFrom(types_pb2.Vector3(x=hi[0], y=hi[1], z=hi[2]))
