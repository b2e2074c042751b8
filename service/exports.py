"""ExportMap files: the formats are the mapper's (mapper.io); this module only decides what is
done under the session lock.

Why: compressing a VOXELS_NPZ of 1 M voxels takes seconds; under the session lock that stalled
every frame and query of the session for as long. Only a copy of the map's arrays is taken
under the lock (SemanticVoxelMap.copy: ~31 B per voxel, a memcpy) and the file is encoded from
the copy after the lock is released. MESH_PLY still needs the live TSDF (Open3D's grid has no
cheap copy), bounded by max_tsdf_blocks. Measured times: docs/service.md.
"""
from __future__ import annotations

from typing import Any

from matmap.mapper.io import material_mesh_ply, points_ply, voxels_npz
from matmap.service.errors import FailedPrecondition
from matmap.v1 import mapping_pb2


def export_bytes(session: Any, fmt: int, palette) -> bytes:
    """The whole file of one export format. Takes the session lock only to copy the map."""
    if fmt == mapping_pb2.EXPORT_FORMAT_MESH_PLY:
        if session.tsdf is None:
            raise FailedPrecondition("format MESH_PLY: this session has no TSDF (create it with config.enable_tsdf)")
        with session.lock:  # TSDF mesh, vertices coloured by the material map
            return material_mesh_ply(session.tsdf, session.voxel_map, palette)
    with session.lock:
        voxel_map = session.voxel_map.copy()
    if fmt == mapping_pb2.EXPORT_FORMAT_VOXELS_NPZ:
        return voxels_npz(voxel_map)
    return points_ply(voxel_map, palette=palette)
