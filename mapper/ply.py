"""Binary PLY writers: semantic point cloud (one point per voxel) and material-coloured mesh.

Point properties: x y z (float, m), red green blue (uchar: material palette colour, or the
observed colour with color_by='rgb'), label (uchar, class index), confidence (float,
posterior of the label), observations (ushort), rgb_red rgb_green rgb_blue (uchar, observed
colour). Any PLY reader (Open3D, MeshLab, CloudCompare, plyfile) reads the extra properties.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from matmap.mapper.classes import MINC_PALETTE

_VERTEX_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"),
                          ("blue", "u1"), ("label", "u1"), ("confidence", "<f4"),
                          ("observations", "<i4"), ("rgb_red", "u1"), ("rgb_green", "u1"),
                          ("rgb_blue", "u1")])
_PLY_TYPES = {"<f4": "float", "|u1": "uchar", "<u2": "ushort", "<i4": "int"}


def palette_array(palette, num_classes: int) -> np.ndarray:
    pal = np.asarray(MINC_PALETTE if palette is None else palette, dtype=np.uint8).reshape(-1, 3)
    if pal.shape[0] < num_classes:  # more classes than colours: repeat a grey
        pal = np.vstack([pal, np.full((num_classes - pal.shape[0], 3), 128, np.uint8)])
    return pal


def _write(path: Path, header_lines: list[str], blobs: list[bytes]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    header = "\n".join(["ply", "format binary_little_endian 1.0", *header_lines, "end_header"]) + "\n"
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(header.encode("ascii"))
        for b in blobs:
            f.write(b)
    tmp.replace(path)


def export_map_ply(vmap, path, *, color_by: str = "material", min_observations: int = 1,
                   palette=None) -> int:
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
    _write(Path(path), lines, [rec.tobytes()])
    return int(rec.size)


def write_mesh_ply(path, vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray,
                   labels: np.ndarray | None = None) -> int:
    """Binary PLY triangle mesh: vertices float [V,3], triangles int [T,3], colors uint8 [V,3],
    optional per-vertex labels uint8 [V] (255 = unmapped). Returns the triangle count."""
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
    _write(Path(path), lines, [rec.tobytes(), faces.tobytes()])
    return int(faces.size)
