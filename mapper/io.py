"""The mapper's files: export formats (points PLY, material mesh PLY, voxels NPZ), atomic writes
and bounded reads. The one place that writes or reads bytes for a map (persistence.py holds the
snapshot format and uses write_atomic / read_bounded from here).

Formats (`EXPORT_FORMATS`, names as the service's ExportFormat without the enum prefix):
- points_ply: binary PLY, one point per voxel: x y z (float, m), red green blue (uchar: material
  palette colour, or the observed colour with color_by='rgb'), label (uchar), confidence
  (float, posterior of the label), observations (int), rgb_red rgb_green rgb_blue (uchar,
  observed colour). Any PLY reader (Open3D, MeshLab, CloudCompare, plyfile) reads the extras.
- mesh_ply: the TSDF's triangle mesh, vertices coloured by the material map (label per vertex,
  255 = unmapped).
- voxels_npz: raw voxels, see `voxels_npz`.
Builders return bytes (the service streams them); `write_*` helpers write a file atomically.
"""
from __future__ import annotations

import errno
import io
import os
import secrets
import stat
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from matmap.mapper.classes import palette_array
from matmap.mapper.errors import SnapshotError

EXPORT_FORMATS = ("points_ply", "mesh_ply", "voxels_npz")

_VERTEX_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"),
                          ("blue", "u1"), ("label", "u1"), ("confidence", "<f4"),
                          ("observations", "<i4"), ("rgb_red", "u1"), ("rgb_green", "u1"),
                          ("rgb_blue", "u1")])
_PLY_TYPES = {"<f4": "float", "|u1": "uchar", "<u2": "ushort", "<i4": "int"}


# ---------------------------------------------------------------------------------- files
def write_file_synced(path: Path, data: bytes) -> None:
    """Write and fsync one file."""
    with open(path, "wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())


def write_atomic(path: str | Path, data: bytes, *,
                 write_file: Optional[Callable[[Path, bytes], None]] = None) -> None:
    """tmp file in the same folder (`.<name>.<random>.tmp`), fsync, rename over `path`, fsync the
    folder: a crash leaves the old file or the new one, never a torn one (at most a tmp
    leftover). OSError propagates (the caller words it); the tmp file is removed on failure.
    write_file: how the tmp file is written (default write_file_synced; tests inject faults)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    try:
        (write_file or write_file_synced)(tmp, data)
        os.replace(tmp, path)
        fsync_dir(path.parent)
    except BaseException:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise


def fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some file systems cannot fsync a directory; the rename is still atomic
    finally:
        os.close(fd)


def read_bounded(path: str | Path, max_bytes: int | None, what: str = "map snapshot") -> bytes:
    """The bytes of a regular file, refusing (SnapshotError) before reading when it is larger
    than max_bytes, and refusing symlinks (O_NOFOLLOW: a planted link cannot pull a file from
    outside the folder). The size comes from fstat of the opened file, so it cannot change
    between the check and the read; at most max_bytes + 1 bytes are ever read."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise SnapshotError(f"{what} {path} does not exist") from None
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise SnapshotError(f"{what} {path} is a symbolic link; refused") from None
        raise
    with os.fdopen(fd, "rb") as handle:
        info = os.fstat(handle.fileno())
        if not stat.S_ISREG(info.st_mode):
            raise SnapshotError(f"{what} {path} is not a regular file")
        if max_bytes is not None and info.st_size > max_bytes:
            raise SnapshotError(f"{what} {path.name} is {info.st_size} bytes, over the {max_bytes}-byte limit; "
                                f"not read")
        data = handle.read() if max_bytes is None else handle.read(max_bytes + 1)
    if max_bytes is not None and len(data) > max_bytes:
        raise SnapshotError(f"{what} {path.name} grew past the {max_bytes}-byte limit while read")
    return data


# ---------------------------------------------------------------------------------- formats
def _ply(header_lines: list[str], blobs: list[bytes]) -> bytes:
    header = "\n".join(["ply", "format binary_little_endian 1.0", *header_lines, "end_header"]) + "\n"
    return b"".join([header.encode("ascii"), *blobs])


def points_ply(vmap, *, color_by: str = "material", min_observations: int = 1, palette=None) -> bytes:
    """The map as a binary PLY point cloud (see the module docstring)."""
    if color_by not in ("material", "rgb"):
        raise ValueError(f"color_by must be 'material' or 'rgb', got {color_by!r}")
    v = vmap.voxel_arrays()
    keep = v.observations >= min_observations
    pal = palette_array(palette, vmap.num_classes)
    rec = np.zeros(int(keep.sum()), _VERTEX_DTYPE)
    rec["x"], rec["y"], rec["z"] = (v.centers[keep, i] for i in range(3))
    shown = pal[v.labels[keep]] if color_by == "material" else v.colors[keep]
    rec["red"], rec["green"], rec["blue"] = (shown[:, i] for i in range(3))
    rec["label"] = v.labels[keep]
    rec["confidence"] = v.confidence[keep]
    rec["observations"] = v.observations[keep]
    rec["rgb_red"], rec["rgb_green"], rec["rgb_blue"] = (v.colors[keep, i] for i in range(3))
    lines = [f"comment matmap semantic voxel map, voxel_size_m {vmap.voxel_size_m}",
             "comment classes " + ",".join(vmap.class_names),
             f"element vertex {rec.size}"]
    lines += [f"property {_PLY_TYPES[_VERTEX_DTYPE[n].str]} {n}" for n in _VERTEX_DTYPE.names]
    return _ply(lines, [rec.tobytes()])


def mesh_ply(vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray,
             labels: np.ndarray | None = None) -> bytes:
    """Binary PLY triangle mesh: vertices float [V,3], triangles int [T,3], colors uint8 [V,3],
    optional per-vertex labels uint8 [V] (255 = unmapped)."""
    vertices = np.asarray(vertices, np.float32)
    colors = np.asarray(colors, np.uint8)
    triangles = np.asarray(triangles, np.int32)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if labels is not None:
        fields.append(("label", "u1"))
    vdt = np.dtype(fields)
    rec = np.zeros(vertices.shape[0], vdt)
    rec["x"], rec["y"], rec["z"] = vertices.T
    rec["red"], rec["green"], rec["blue"] = colors.T
    if labels is not None:
        rec["label"] = labels
    faces = np.zeros(triangles.shape[0], np.dtype([("n", "u1"), ("v", "<i4", (3,))]))
    faces["n"] = 3
    faces["v"] = triangles
    lines = ["comment matmap material mesh", f"element vertex {rec.size}"]
    lines += [f"property {_PLY_TYPES[vdt[n].str]} {n}" for n in vdt.names]
    lines += [f"element face {faces.size}", "property list uchar int vertex_indices"]
    return _ply(lines, [rec.tobytes(), faces.tobytes()])


def material_mesh_ply(tsdf, vmap=None, palette=None) -> bytes:
    """The TSDF's mesh (mapper.tsdf.DenseGeometry), coloured by the material map when given."""
    return mesh_ply(*tsdf.triangle_mesh(vmap, palette))


def voxels_npz(vmap) -> bytes:
    """Raw voxels as an .npz: coords int32 [N,3] (voxel indices; centre = (coords + 0.5) *
    voxel_size_m), centers float32 [N,3] m, labels uint8 [N], confidence float32 [N],
    observations uint8 [N], colors uint8 [N,3], log_probs float32 [N,C] (log posteriors),
    classes, voxel_size_m."""
    arrays = vmap.voxel_arrays()
    payload = {
        "coords": np.asarray(vmap.store.coords(), np.int32),
        "centers": arrays.centers, "labels": arrays.labels, "confidence": arrays.confidence,
        "observations": arrays.observations, "colors": arrays.colors,
        "log_probs": np.log(np.maximum(arrays.probabilities, np.finfo(np.float32).tiny)).astype(np.float32),
        "classes": np.asarray(list(vmap.class_names)),
        "voxel_size_m": np.asarray(vmap.voxel_size_m),
    }
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **payload)
    return buffer.getvalue()


def write_points_ply(vmap, path: str | Path, **options) -> int:
    """points_ply written atomically to path; returns the number of points."""
    data = points_ply(vmap, **options)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, data)
    return _ply_count(data, b"element vertex ")


def write_mesh_ply(path: str | Path, vertices, triangles, colors, labels=None) -> int:
    """mesh_ply written atomically to path; returns the triangle count."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, mesh_ply(vertices, triangles, colors, labels))
    return int(np.asarray(triangles).shape[0])


def _ply_count(data: bytes, key: bytes) -> int:
    start = data.index(key) + len(key)
    return int(data[start:data.index(b"\n", start)])
