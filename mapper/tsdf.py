"""Optional dense geometry: a TSDF in an Open3D VoxelBlockGrid, meshed and coloured by material.

The semantic map stores labels on surface voxels; the TSDF gives a watertight-looking
surface. Mesh vertices take the dominant material of the semantic voxel they fall in
(label 255 and grey where the semantic map has no voxel).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from matmap.mapper.classes import palette_array
from matmap.mapper.geometry import Intrinsics, check_pose, metres_to_depth_units


@dataclass
class FramePlan:
    """One frame's Open3D inputs and the blocks it touches (DenseGeometry.plan)."""

    depth: object      # open3d.t.geometry.Image, uint16 millimetres
    k: object          # open3d.core.Tensor 3x3
    ext: object        # open3d.core.Tensor 4x4 world-to-camera
    coords: object     # open3d.core.Tensor [B, 3] block coordinates; None: the frame touches no block
    new_blocks: int    # how many of coords the grid does not hold yet
    capacity_after: int  # block slots allocated after it: Open3D doubles its hash map while
    #                      size + len(coords) exceeds the capacity (existing blocks count too)


# Open3D's VoxelBlockGrid.compute_unique_block_coordinates looks at every 4th pixel of every
# 4th row only (its DepthTouch kernel's down_factor), and raises when none of those has a depth
# in (0, depth_max): "No block is touched in TSDF volume".
_TOUCH_STRIDE = 4
_NO_BLOCK = "No block is touched"


def _touches_blocks(depth_mm: np.ndarray, max_depth: float) -> bool:
    """Whether Open3D will find a block to touch in this frame: a pixel of its sampling lattice
    with 0 < d < max_depth (d in metres; the bound is pulled in by 1e-6 so that Open3D's float32
    test agrees on pixels at the edge)."""
    s = _TOUCH_STRIDE
    sampled = depth_mm[:depth_mm.shape[0] // s * s:s, :depth_mm.shape[1] // s * s:s]
    limit_mm = max_depth * 1000.0 * (1.0 - 1e-6)
    return bool(np.any((sampled > 0) & (sampled < limit_mm)))


class DenseGeometry:
    """TSDF + colour fusion (Open3D VoxelBlockGrid, 16^3 blocks, CPU)."""

    def __init__(self, voxel_size_m: float = 0.01, *, block_resolution: int = 16, initial_blocks: int = 4000,
                 max_depth: float = 4.0, trunc_voxel_multiplier: float = 8.0) -> None:
        from matmap.mapper.open3d_runtime import load as load_open3d
        o3d = load_open3d()
        import open3d.core as o3c
        if not voxel_size_m > 0:
            raise ValueError(f"voxel_size_m must be > 0, got {voxel_size_m!r}")
        self._o3d, self._o3c = o3d, o3c
        self.voxel_size_m = float(voxel_size_m)
        self.max_depth = float(max_depth)
        self.trunc = float(trunc_voxel_multiplier)
        self.grid = o3d.t.geometry.VoxelBlockGrid(
            ("tsdf", "weight", "color"), (o3c.float32, o3c.float32, o3c.float32), ((1,), (1,), (3,)),
            self.voxel_size_m, block_resolution, initial_blocks, o3c.Device("CPU:0"))
        self.frames = 0

    @property
    def blocks(self) -> int:
        """Allocated blocks (each 16^3 voxels of tsdf, weight, colour: 80 KiB)."""
        return int(self.grid.hashmap().size())

    def plan(self, depth_m: np.ndarray, intrinsics: Intrinsics, camera_to_world) -> "FramePlan":
        """The blocks a frame would touch, and how many of them are new, before anything is
        allocated in the grid (a caller can refuse a frame that would grow the TSDF too much)."""
        o3d, o3c = self._o3d, self._o3c
        pose = check_pose(camera_to_world)
        if intrinsics.skew != 0:
            raise ValueError("DenseGeometry: Open3D's TSDF has no skew term (intrinsics.skew must be 0)")
        depth_mm = metres_to_depth_units(depth_m, 1000.0)  # NaN, inf: invalid (0); clipped, no overflow
        depth = o3d.t.geometry.Image(o3c.Tensor(depth_mm))
        k = o3c.Tensor(intrinsics.matrix())
        ext = o3c.Tensor(np.linalg.inv(pose))
        # A frame with no depth Open3D samples in (0, max_depth) (a camera facing the sky, a
        # covered lens, sparse depth) adds nothing to the TSDF; Open3D would raise for it.
        empty = FramePlan(depth, k, ext, None, 0, max(1, int(self.grid.hashmap().capacity())))
        if not _touches_blocks(depth_mm, self.max_depth):
            return empty
        try:
            coords = self.grid.compute_unique_block_coordinates(depth, k, ext, 1000.0, self.max_depth, self.trunc)
        except RuntimeError as exc:  # the same case, should Open3D sample differently than assumed
            if _NO_BLOCK in str(exc):
                return empty
            raise
        _, found = self.grid.hashmap().find(coords)
        touched = int(coords.shape[0])
        new = touched - int(found.to(o3c.int64).sum().item())
        hashmap = self.grid.hashmap()
        capacity = max(1, int(hashmap.capacity()))
        while int(hashmap.size()) + touched > capacity:
            capacity *= 2
        return FramePlan(depth, k, ext, coords, new, capacity)

    @property
    def capacity(self) -> int:
        """Allocated block slots (memory follows the capacity, ~83 KiB per slot, not the blocks)."""
        return int(self.grid.hashmap().capacity())

    def integrate(self, depth_m: np.ndarray, rgb: np.ndarray, intrinsics: Intrinsics, camera_to_world,
                  plan: "FramePlan | None" = None) -> None:
        """depth_m float32 [H,W] metres, rgb uint8 [H,W,3], camera_to_world 4x4; `plan` from
        plan() of the same frame saves computing its blocks twice."""
        o3d, o3c = self._o3d, self._o3c
        plan = plan or self.plan(depth_m, intrinsics, camera_to_world)
        if plan.coords is None:  # no valid depth: nothing to fuse (Open3D would raise)
            return
        color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(rgb, dtype=np.uint8)))
        self.grid.integrate(plan.coords, plan.depth, color, plan.k, plan.ext, 1000.0, self.max_depth, self.trunc)
        self.frames += 1

    def triangle_mesh(self, semantic_map=None, palette=None):
        """(vertices float32 [V,3], triangles int32 [T,3], colors uint8 [V,3], labels uint8 [V])."""
        if self.blocks == 0:  # nothing fused yet (Open3D raises on an empty grid): an empty mesh
            return (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.uint8),
                    np.zeros(0, np.uint8))
        mesh = self.grid.extract_triangle_mesh().to_legacy()
        v = np.asarray(mesh.vertices, np.float32)
        tri = np.asarray(mesh.triangles, np.int32)
        colors = (np.clip(np.asarray(mesh.vertex_colors), 0, 1) * 255).astype(np.uint8) if mesh.has_vertex_colors() \
            else np.full((v.shape[0], 3), 160, np.uint8)
        labels = np.full(v.shape[0], 255, np.uint8)
        if semantic_map is not None and v.shape[0]:
            idx = semantic_map.lookup(v)
            hit = idx >= 0
            if hit.any():
                arr = semantic_map.voxel_arrays(idx[hit])
                labels[hit] = arr.labels
                pal = palette_array(palette, semantic_map.num_classes)
                colors[hit] = pal[arr.labels]
                colors[~hit] = 160
        return v, tri, colors, labels
