"""ExportMap files, encoded outside the session lock.

Why: compressing a VOXELS_NPZ of 1 M voxels takes ~7 s; under the session lock that stalled
every frame and query of the session for as long. Now only a copy of the map's arrays is taken
under the lock (~31 B per voxel, a memcpy: milliseconds) and the file is encoded from the copy
after the lock is released. MESH_PLY still needs the live TSDF (Open3D's grid has no cheap
copy), bounded by max_tsdf_blocks.
"""
from __future__ import annotations

import copy
import io
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from matmap.v1 import mapping_pb2
from matmap.service.errors import FailedPrecondition


def frozen_copy(voxel_map: Any) -> Any:
    """A copy of a SemanticVoxelMap whose store arrays are private (caller holds the session
    lock); the live map can go on changing while the copy is encoded."""
    clone = copy.copy(voxel_map)
    store = copy.copy(voxel_map.store)
    for name, value in vars(voxel_map.store).items():
        if isinstance(value, np.ndarray):
            setattr(store, name, value.copy())
    clone.store = store
    return clone


def export_bytes(session: Any, fmt: int, palette) -> bytes:
    """The whole file of one export format. Takes the session lock only to copy the map."""
    if fmt == mapping_pb2.MESH_PLY:
        if session.tsdf is None:
            raise FailedPrecondition("format MESH_PLY: this session has no TSDF (create it with config.enable_tsdf)")
        with session.lock:  # TSDF mesh, vertices coloured by the material map
            return _via_file(lambda path: session.tsdf.export_mesh_ply(path, session.voxel_map, palette))
    with session.lock:
        voxel_map = frozen_copy(session.voxel_map)
    if fmt == mapping_pb2.VOXELS_NPZ:
        return voxels_npz(voxel_map)
    return _via_file(lambda path: voxel_map.export_ply(path, palette=palette))


def _via_file(write) -> bytes:
    with tempfile.TemporaryDirectory(prefix="matmap-export-") as tmp:
        path = Path(tmp) / "map.ply"
        write(path)
        return path.read_bytes()


def voxels_npz(voxel_map: Any) -> bytes:
    """Raw voxels as an .npz: coords int32 [N,3] (voxel indices; centre = (coords + 0.5) *
    voxel_size_m), centers float32 [N,3] m, labels uint8 [N], confidence float32 [N],
    observations uint16 [N], colors uint8 [N,3], log_probs float32 [N,C] (log posteriors),
    classes, voxel_size_m."""
    arrays = voxel_map.voxel_arrays()
    payload = {
        "coords": np.asarray(voxel_map.store.coords(), np.int32),
        "centers": arrays.centers, "labels": arrays.labels, "confidence": arrays.confidence,
        "observations": arrays.observations, "colors": arrays.colors,
        "log_probs": np.log(np.maximum(arrays.probabilities, np.finfo(np.float32).tiny)).astype(np.float32),
        "classes": np.asarray(list(voxel_map.class_names)),
        "voxel_size_m": np.asarray(voxel_map.voxel_size_m),
    }
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **payload)
    return buffer.getvalue()
