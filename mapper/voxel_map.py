"""SemanticVoxelMap: sparse voxels carrying a Bayesian distribution over material classes.

Each frame: back-project valid depth pixels (eq. 4), bin them into voxels, average the class
probabilities of the pixels in each voxel (one measurement per voxel per frame), and apply
eq. 5 in log space (see mapper.fusion). Storage: mapper.voxel_store (31 B/voxel at 23 classes
with the default uint8 log storage).

Bounded memory: `max_voxels` caps the map. When a frame would exceed it, eviction='farthest'
drops the voxels farthest from the current camera down to eviction_low_water x max_voxels
(so the O(M) pass runs rarely; a robot's workspace is around it, and this needs no per-voxel
timestamp, which would break the 32 B budget), eviction='refuse' keeps
the map as is and refuses the new voxels that do not fit (nearest to the camera are admitted
first). `clearing_radius_m` (optional) clears voxels farther than that from the camera
after each frame, keeping a local map.

integrate_frame runs compiled kernels (mapper.kernels, backend='numba', the default) or the
numpy/scipy reference path below (backend='numpy'); both build the same map.
"""
from __future__ import annotations

import copy
import os
import time
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from matmap.mapper.config import FRAME_DEFAULTS as _F
from matmap.mapper.config import MAP_DEFAULTS as _D
from matmap.mapper.config import MapConfig
from matmap.mapper.fusion import (LogCodec, aggregate_frame, aggregate_frame_planes, measurement_log_likelihood,
                           measurement_log_likelihood_cm, softmax_rows)
from matmap.mapper import kernels, queries
from matmap.mapper.errors import OutOfRangeError
from matmap.mapper.geometry import (Intrinsics, check_pixel_selection, check_pose, check_reach, max_ray_norm, ray_table,
                             valid_pixels)
from matmap.mapper.queries import RegionAnswer
from matmap.mapper.regions import Box, OrientedBox, Point, Region, Sphere
from matmap.mapper.keys import COORD_MAX, COORD_MIN, EXTENT_VOXELS, X_OFFSET, keys_to_coords, sort_keys
from matmap.mapper.threads import AUTO_THREADS, THREADS_ENV, mapper_threads
from matmap.mapper.store_merge import insert_rows
from matmap.mapper.voxel_store import COUNT_MAX, VoxelStore

BACKENDS = ("numba", "numpy")
_NO_COLOR = np.zeros(0, np.uint8)


@dataclass(frozen=True)
class FrameStats:
    points: int            # valid depth pixels used
    voxels_updated: int    # voxels that received this frame's measurement (old + new)
    voxels_created: int = 0
    voxels_evicted: int = 0
    voxels_refused: int = 0


@dataclass(frozen=True)
class MapStats:
    voxels: int
    blocks: int            # occupied 8x8x8-voxel blocks (for comparison with block-hash maps)
    bytes: int             # every array the map holds, keys and index included
    bytes_per_voxel: float
    frames: int


@dataclass
class VoxelArrays:
    """Per-voxel arrays: centres float32 [K,3] (m), labels uint8 [K], confidence float32 [K]
    (posterior of the label), observations uint8 [K] (saturating at 255), colors uint8 [K,3],
    probabilities float32 [K,C] (posteriors)."""

    centers: np.ndarray
    labels: np.ndarray
    confidence: np.ndarray
    observations: np.ndarray
    colors: np.ndarray
    probabilities: np.ndarray

    def __len__(self) -> int:
        return int(self.labels.size)


def camera_columns(flat: np.ndarray, depth_m: np.ndarray, k: Intrinsics) -> list[np.ndarray]:
    """Back-projected camera coordinates (X, Y, Z) of flat pixel indices, 3 float32 [N] columns."""
    x_n, y_n = ray_table(k)
    z = depth_m.ravel()[flat].astype(np.float32, copy=False)
    return [x_n[flat] * z, y_n[flat] * z, z]


@lru_cache(maxsize=8)
def _max_ray_norm(k: Intrinsics) -> float:
    """max over pixels of |K^-1 [u, v, 1]| (a camera point is at most depth x this far away)."""
    x_n, y_n = ray_table(k)
    return float(np.sqrt(1.0 + np.max(x_n.astype(np.float64) ** 2 + y_n.astype(np.float64) ** 2)))


def world_voxel_keys(cols: list[np.ndarray], pose: np.ndarray | None, voxel_size_m: float) -> np.ndarray:
    """Sort keys (see keys.sort_keys) of the voxels floor(T p / voxel_size), int64 [N];
    cols = the X, Y, Z float32 columns of the points (camera frame, or world if pose is None)."""
    return _world_voxel_keys(cols, pose, voxel_size_m)


def _world_voxel_keys(cols: list[np.ndarray], pose: np.ndarray | None, voxel_size_m: float,
                      max_radius_m: float | None = None) -> np.ndarray:
    """Sort keys (see keys.sort_keys) of the voxels floor(T p / voxel_size), int64 [N];
    cols = the X, Y, Z float32 columns of the points (camera frame, or world if pose is None).

    Written per component on contiguous columns: numpy's thin [N,3] @ [3,3] matmul goes
    through BLAS threads and was much slower on a busy machine (docs/mapper.md). Voxel coordinates go through
    int32 (a SIMD conversion; float -> int64 is scalar without AVX-512) and y, z are packed in
    uint32 before the one widening to int64."""
    n = cols[0].shape[0]
    inv = np.float32(1.0 / voxel_size_m)
    acc = np.empty(n, np.float32)
    tmp = np.empty(n, np.float32)
    limits = {0: (-X_OFFSET, X_OFFSET - 1), 1: (COORD_MIN, COORD_MAX), 2: (COORD_MIN, COORD_MAX)}
    coords = []
    if max_radius_m is not None and pose is not None:
        # |R p + t| <= |t_i| + |p| per axis: when even that bound is inside the key range, the
        # per-axis min/max passes are not needed
        reach = (np.abs(pose[:3, 3]) + max_radius_m) / voxel_size_m + 2.0
        in_range = bool(reach[0] < X_OFFSET and np.all(reach[1:] < -COORD_MIN))
    else:
        in_range = False
    for i in range(3):
        if pose is None:
            np.multiply(cols[i], inv, out=acc)
        else:
            r = pose[i, :3] * inv
            np.multiply(cols[0], np.float32(r[0]), out=acc)
            np.multiply(cols[1], np.float32(r[1]), out=tmp)
            acc += tmp
            np.multiply(cols[2], np.float32(r[2]), out=tmp)
            acc += tmp
            acc += np.float32(pose[i, 3] * inv)
        np.floor(acc, out=acc)
        if n and not in_range and (acc.min() < limits[i][0] or acc.max() > limits[i][1]):
            raise OutOfRangeError(f"voxel {'xyz'[i]} coordinates must lie in [{limits[i][0]}, {limits[i][1]}] "
                             f"voxels from the origin; a point is too far away")
        coords.append(acc.astype(np.int32))
    keys = coords[0].astype(np.int64)
    keys += X_OFFSET
    keys <<= 32
    yz = coords[1].view(np.uint32)
    yz += np.uint32(-COORD_MIN)        # y - COORD_MIN in [0, 65535]: the uint32 view is exact
    yz <<= np.uint32(16)
    z = coords[2].view(np.uint32)
    z += np.uint32(-COORD_MIN)
    yz |= z
    keys |= yz
    return keys


def probs_to_rows(probs: np.ndarray, extra: np.ndarray | None = None) -> np.ndarray:
    """float32 [C,h,w] (+ extra [h,w,E] channels, e.g. colour) -> C-contiguous [h*w, C+E]."""
    c, h, w = probs.shape
    planes = [np.ascontiguousarray(probs[k]) for k in range(c)]
    if extra is not None:
        planes += [np.ascontiguousarray(extra[:, :, k], dtype=np.float32) for k in range(extra.shape[2])]
    if len(planes) <= 512:  # cv2.merge's channel limit
        return cv2.merge(planes).reshape(h * w, len(planes))
    return np.ascontiguousarray(np.stack(planes, axis=-1).reshape(h * w, len(planes)))


class SemanticVoxelMap:
    """Sparse semantic voxel map (see module docstring). Coordinates in metres, world frame."""

    def __init__(self, class_names, voxel_size_m: float = _D.voxel_size_m, *,
                 probability_floor: float = _D.probability_floor,
                 measurement_confidence: float = _D.measurement_confidence, max_voxels: int | None = _D.max_voxels,
                 eviction: str = _D.eviction, eviction_low_water: float = _D.eviction_low_water,
                 clearing_radius_m: float | None = _D.clearing_radius_m,
                 log_storage: str = _D.log_storage, log_range: float = _D.log_range,
                 backend: str = "numba", threads: int | None = None) -> None:
        """Defaults: mapper.config.MapConfig (also `from_config`)."""
        self.class_names = tuple(str(c) for c in class_names)
        if len(self.class_names) < 2:
            raise ValueError(f"class_names needs at least 2 classes, got {len(self.class_names)}")
        if not (np.isfinite(voxel_size_m) and voxel_size_m > 0):
            raise ValueError(f"voxel_size_m must be > 0 metres, got {voxel_size_m!r}")
        if not (0 < probability_floor < 1.0 / len(self.class_names)):
            raise ValueError(f"probability_floor must be in (0, 1/C), got {probability_floor!r}")
        if not (0 < measurement_confidence <= 1):
            raise ValueError(f"measurement_confidence must be in (0, 1], got {measurement_confidence!r}")
        if max_voxels is not None and max_voxels < 0:
            raise ValueError(f"max_voxels must be >= 0 (0 or None = unlimited), got {max_voxels!r}")
        if not (0 < eviction_low_water <= 1):
            raise ValueError(f"eviction_low_water must be in (0, 1], got {eviction_low_water!r}")
        if eviction not in ("farthest", "refuse"):
            raise ValueError(f"eviction must be 'farthest' or 'refuse', got {eviction!r}")
        if clearing_radius_m is not None and not clearing_radius_m > 0:
            raise ValueError(f"clearing_radius_m must be > 0 or None, got {clearing_radius_m!r}")
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if threads is not None and (int(threads) != threads or threads < 1):
            raise ValueError(f"threads must be a positive integer or None, got {threads!r}")
        self.voxel_size_m = float(voxel_size_m)
        self.probability_floor = float(probability_floor)
        self.measurement_confidence = float(measurement_confidence)
        self.max_voxels = int(max_voxels) if max_voxels else None
        self.eviction = eviction
        self.eviction_low_water = float(eviction_low_water)
        self.clearing_radius_m = None if clearing_radius_m is None else float(clearing_radius_m)
        self.codec = LogCodec(log_storage, log_range)
        self.store = VoxelStore(len(self.class_names), self.codec.dtype)
        self.frames = 0
        # integrate_frame's per-frame path: 'numba' (mapper.kernels, compiled, multi-threaded)
        # or 'numpy' (the reference it is tested against). threads=None: $MATMAP_MAPPER_THREADS,
        # else 1 or all the CPUs this process may use (affinity, cgroup quota), whichever has
        # been faster for this frame geometry (mapper.threads.mapper_threads, ThreadChooser)
        self.backend = backend
        self.threads = None if threads is None else int(threads)

    @classmethod
    def from_config(cls, class_names, config: MapConfig = _D, *, backend: str = "numba",
                    threads: int | None = None) -> "SemanticVoxelMap":
        return cls(class_names, backend=backend, threads=threads, **config.to_dict())

    @property
    def config(self) -> MapConfig:
        """This map's settings (what a snapshot saves)."""
        return MapConfig(voxel_size_m=self.voxel_size_m, probability_floor=self.probability_floor,
                         measurement_confidence=self.measurement_confidence, max_voxels=self.max_voxels,
                         eviction=self.eviction, eviction_low_water=self.eviction_low_water,
                         clearing_radius_m=self.clearing_radius_m, log_storage=self.codec.kind,
                         log_range=self.codec.log_range)

    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    def __len__(self) -> int:
        return len(self.store)

    @property
    def extent_m(self) -> np.ndarray:
        """Half extents (m) per axis x, y, z: the map holds points with |p_i| < extent_m[i]
        (keys.EXTENT_VOXELS x voxel size: +-655 m on y and z at 2 cm)."""
        return np.asarray(EXTENT_VOXELS, np.float64) * self.voxel_size_m

    def camera_reach_m(self, intrinsics: Intrinsics, max_depth: float) -> float:
        """The farthest a point seen at depth <= max_depth can be from the camera centre, plus
        two voxels for the float32 voxel arithmetic."""
        return float(max_depth) * max_ray_norm(intrinsics) + 2.0 * self.voxel_size_m

    def check_camera(self, camera_to_world: np.ndarray, intrinsics: Intrinsics, max_depth: float,
                     name: str = "camera_to_world") -> None:
        """Bounded translations: OutOfRangeError unless everything this camera can see lies in
        the map's extent, |t_i| + camera_reach_m <= extent_m[i] (checked before any work)."""
        check_reach(camera_to_world, self.camera_reach_m(intrinsics, max_depth), self.extent_m, name)

    # ------------------------------------------------------------------ integration
    def integrate_frame(self, depth_m: np.ndarray, probs: np.ndarray, intrinsics: Intrinsics,
                        camera_to_world: np.ndarray, *, color: np.ndarray | None = None,
                        min_depth: float = _F.min_depth_m, max_depth: float = _F.max_depth_m,
                        stride: int = _F.pixel_stride) -> FrameStats:
        """Fuse one RGB-D frame. depth_m float32 [H,W] metres (0/NaN invalid), probs float32
        [C,h,w] at any size (each depth pixel reads its nearest probs pixel), color uint8
        [H,W,3] | None, camera_to_world 4x4. backend 'numba': mapper.kernels (the same map
        as the numpy path, see docs/mapper.md); call warm_up_kernels() first to keep the JIT
        compile out of the first frame."""
        depth_m = np.asarray(depth_m)
        if depth_m.dtype not in (np.float32, np.float64) or depth_m.ndim != 2:
            raise ValueError(f"depth_m must be float32 [H,W] metres (use depth_to_metres), got "
                             f"{depth_m.dtype} {depth_m.shape}")
        if depth_m.shape != (intrinsics.height, intrinsics.width):
            raise ValueError(f"depth_m shape {depth_m.shape} does not match intrinsics "
                             f"{intrinsics.height}x{intrinsics.width}")
        probs = self._check_probs(probs, ndim=3)
        pose = check_pose(camera_to_world)
        check_pixel_selection(min_depth=min_depth, max_depth=max_depth, stride=stride)
        self.check_camera(pose, intrinsics, max_depth)
        if color is not None:
            color = np.asarray(color)
            if color.dtype != np.uint8 or color.shape != depth_m.shape + (3,):
                raise ValueError(f"color must be uint8 [H,W,3] matching depth {depth_m.shape}, got "
                                 f"{color.dtype} {color.shape}")
        if self.backend == "numba" and max(depth_m.size * 3, probs[0].size) < 2**31:  # int32 pixel indices
            return self._integrate_frame_compiled(depth_m, probs, intrinsics, pose, color,
                                                  min_depth=min_depth, max_depth=max_depth, stride=stride)
        flat = valid_pixels(depth_m, min_depth=min_depth, max_depth=max_depth, stride=stride)
        if flat.size == 0:
            self.frames += 1
            return FrameStats(points=0, voxels_updated=0)
        h, w = depth_m.shape
        c, ph, pw = probs.shape
        # int32 pixel indices: the sparse kernels take int32, so the gathers move half the bytes
        flat_i = flat.astype(np.int32) if h * w < 2**31 else flat
        if (ph, pw) == (h, w):
            prob_index = flat_i
        else:  # nearest probs pixel, centre-aligned
            rows, cols = np.divmod(flat, w)
            row_map = np.minimum(((np.arange(h) + 0.5) * (ph / h)).astype(np.int64), ph - 1)
            col_map = np.minimum(((np.arange(w) + 0.5) * (pw / w)).astype(np.int64), pw - 1)
            prob_index = row_map[rows] * pw + col_map[cols]
        points = camera_columns(flat, depth_m, intrinsics)
        # class-major planes [C, ph*pw] (a view): the per-class segment sums read them in place,
        # so there is no [C,h,w] -> [h*w,C] layout change (see aggregate_frame_planes)
        planes = np.ascontiguousarray(probs).reshape(c, ph * pw)
        color_rows = None if color is None else color.reshape(-1, 3).astype(np.float32)
        keys = _world_voxel_keys(points, pose, self.voxel_size_m, max_depth * _max_ray_norm(intrinsics))
        ukeys, mean_cm, mean_color = aggregate_frame_planes(keys, planes, prob_index, color_rows,
                                                            None if color is None else flat_i)
        meas_cm = measurement_log_likelihood_cm(mean_cm, confidence=self.measurement_confidence,
                                                floor=self.probability_floor)
        return self._fuse(ukeys, meas_cm, mean_color, pose, int(flat.size))

    def _integrate_frame_compiled(self, depth_m: np.ndarray, probs: np.ndarray, intrinsics: Intrinsics,
                                  pose: np.ndarray, color: np.ndarray | None, *, min_depth: float,
                                  max_depth: float, stride: int) -> FrameStats:
        """integrate_frame through mapper.kernels (same semantics; arguments already checked)."""
        check_pixel_selection(min_depth=min_depth, max_depth=max_depth, stride=stride)
        t0 = time.perf_counter()
        threads = mapper_threads(self.threads)
        c, ph, pw = probs.shape
        auto = None
        if self.threads is None and not os.environ.get(THREADS_ENV):  # 1 or all: the faster
            auto = (depth_m.shape, (ph, pw), int(stride), len(self.store) > 0)
            threads = AUTO_THREADS.pick(auto, threads)
        x_n, y_n = ray_table(intrinsics)
        color_flat = _NO_COLOR if color is None else np.ascontiguousarray(color).reshape(-1)
        points, ukeys, meas, mean_color, nonfinite = kernels.frame_measurements(
            np.ascontiguousarray(depth_m), np.ascontiguousarray(probs).reshape(c, ph * pw), ph, pw, x_n, y_n,
            pose, self.voxel_size_m, color_flat=color_flat, min_depth=min_depth, max_depth=max_depth,
            stride=int(stride), confidence=self.measurement_confidence, floor=self.probability_floor,
            threads=threads)
        if points == 0:
            self.frames += 1
            return FrameStats(points=0, voxels_updated=0)
        if nonfinite:  # checked before any state changes
            raise ValueError("probs contains NaN or inf")
        index, pos, rows = kernels.apply_measurements(self.store, self.codec, ukeys, meas, mean_color, threads)
        new = np.flatnonzero(index < 0)
        if new.size < ukeys.size:   # (into an empty map every voxel is new: no copies)
            ukeys, pos, rows, mean_color = ukeys[new], pos[new], rows[new], mean_color[new]
        stats = self._admit(keys_to_coords(ukeys), pos, rows, mean_color, pose[:3, 3],
                            hits=int(index.size - new.size))
        if auto is not None:
            AUTO_THREADS.record(auto, threads, time.perf_counter() - t0)
        self.frames += 1
        return FrameStats(points=points, **stats)

    def integrate_points(self, points_world: np.ndarray, probs: np.ndarray,
                         colors: np.ndarray | None = None, *, camera_position=None) -> FrameStats:
        """Fuse one observation set: points_world float [N,3] metres, probs float32 [N,C],
        colors uint8 [N,3] | None. Counts as one frame (one measurement per voxel)."""
        pts = np.asarray(points_world, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points_world must be [N,3], got shape {pts.shape}")
        probs = self._check_probs(probs, ndim=2, channel_axis=1)
        if probs.shape[0] != pts.shape[0]:
            raise ValueError(f"probs has {probs.shape[0]} rows but points_world has {pts.shape[0]}")
        if colors is not None:
            colors = np.asarray(colors)
            if colors.dtype != np.uint8 or colors.shape != pts.shape:
                raise ValueError(f"colors must be uint8 [N,3], got {colors.dtype} {colors.shape}")
        if not np.all(np.isfinite(pts)):
            raise ValueError("points_world contains NaN or inf")
        pose = np.eye(4)
        if camera_position is not None:
            pose[:3, 3] = np.asarray(camera_position, dtype=np.float64)
        if pts.shape[0] == 0:
            self.frames += 1
            return FrameStats(points=0, voxels_updated=0)
        index = np.arange(pts.shape[0])
        cols = [np.ascontiguousarray(pts[:, j]) for j in range(3)]
        return self._integrate(cols, pose, probs, index, colors, index, already_world=True)

    def _check_probs(self, probs, *, ndim: int, channel_axis: int = 0) -> np.ndarray:
        probs = np.asarray(probs)
        if probs.ndim != ndim or probs.shape[channel_axis] != self.num_classes:
            want = "[C,h,w]" if ndim == 3 else "[N,C]"
            raise ValueError(f"probs must be {want} with C={self.num_classes}, got shape {probs.shape}")
        if probs.dtype != np.float32:
            probs = probs.astype(np.float32)
        return probs

    def _integrate(self, points: list[np.ndarray], pose: np.ndarray, features: np.ndarray,
                   prob_index: np.ndarray, colors: np.ndarray | None, color_index: np.ndarray,
                   already_world: bool = False) -> FrameStats:
        """Row-major features [P,C] (integrate_points)."""
        keys = world_voxel_keys(points, None if already_world else pose, self.voxel_size_m)
        ukeys, _, mean_probs, mean_color = aggregate_frame(keys, features, prob_index, colors, color_index)
        meas = measurement_log_likelihood(mean_probs, confidence=self.measurement_confidence,
                                          floor=self.probability_floor)
        return self._fuse(ukeys, np.ascontiguousarray(meas.T), mean_color, pose, int(points[0].shape[0]))

    def _fuse(self, ukeys: np.ndarray, meas_cm: np.ndarray, mean_color: np.ndarray | None,
              pose: np.ndarray, n_points: int) -> FrameStats:
        """Apply one frame's measurements: sorted unique voxel keys [V], class-major log
        likelihoods float32 [C,V], mean colours uint8 [V,3] | None."""
        xyz_u = keys_to_coords(ukeys)
        if not np.isfinite(meas_cm).all():  # checked before any state changes
            raise ValueError("probs contains NaN or inf")
        if mean_color is None:
            mean_color = np.full((xyz_u.shape[0], 3), 128, np.uint8)
        stats = self._update(xyz_u, meas_cm, mean_color, pose[:3, 3])
        self.frames += 1
        return FrameStats(points=n_points, **stats)

    def _update(self, xyz: np.ndarray, meas: np.ndarray, color: np.ndarray, cam: np.ndarray) -> dict:
        store = self.store
        index, pos = store.find(xyz)
        hit = index >= 0
        idx = index[hit]
        all_hit = idx.size == hit.size
        if idx.size:
            # class-major [C,K] throughout (the codec reduces across rows, faster than along a
            # short row); np.take(axis=0) beats fancy-indexing rows here (docs/mapper.md)
            old = self.codec.decode_cm(np.take(store.logp, idx, axis=0))
            old += meas if all_hit else meas[:, hit]
            store.logp[idx] = self.codec.encode_cm(old).T
            n_old = store.count[idx].astype(np.int32)
            w_old = np.minimum(n_old, 255).astype(np.float32)[:, None]
            store.color[idx] = np.rint((np.take(store.color, idx, axis=0) * w_old + (color if all_hit else color[hit]))
                                       / (w_old + 1)).astype(np.uint8)
            store.count[idx] = np.minimum(n_old + 1, COUNT_MAX).astype(np.uint8)
        new = np.flatnonzero(~hit)
        rows = self.codec.encode_cm(meas[:, new]).T if new.size else np.zeros((0, meas.shape[0]), store.log_dtype)
        return self._admit(xyz[new], pos[new], rows, color[new], cam, hits=int(idx.size))

    def _admit(self, xyz: np.ndarray, pos: np.ndarray, rows: np.ndarray, color: np.ndarray,
               cam: np.ndarray, *, hits: int) -> dict:
        """Insert a frame's new voxels (sorted int32 coordinates [n,3], insert positions from
        VoxelStore.find, encoded log rows [n,C], colours uint8 [n,3]) under the memory bound,
        then evict / clear; returns the FrameStats counts (hits = existing voxels updated)."""
        store = self.store
        n_new = xyz.shape[0]
        refused = evicted = 0
        if self.max_voxels is not None and self.eviction == "refuse":
            room = max(self.max_voxels - len(store), 0)
            if n_new > room:
                d = np.linalg.norm(self.voxel_centers(xyz) - cam, axis=1)
                keep = np.sort(np.argsort(d, kind="stable")[:room])
                refused = int(n_new - keep.size)
                n_new = int(keep.size)
                xyz, pos, rows, color = xyz[keep], pos[keep], rows[keep], color[keep]
        if n_new:
            store.insert(xyz, pos, rows, color, np.ones(n_new, np.uint8))
        if self.max_voxels is not None and self.eviction == "farthest" and len(store) > self.max_voxels:
            # evict down to the low-water mark so the O(M) eviction pass runs rarely, not every frame
            target = max(int(self.max_voxels * self.eviction_low_water), 1)
            n_drop = len(store) - target
            d = np.linalg.norm(self.voxel_centers(store.coords()) - cam, axis=1)
            drop = np.argpartition(-d, n_drop - 1)[:n_drop]
            mask = np.ones(len(store), bool)
            mask[drop] = False
            evicted += store.keep(mask)
        if self.clearing_radius_m is not None and len(store):
            d = np.linalg.norm(self.voxel_centers(store.coords()) - cam, axis=1)
            evicted += store.keep(d <= self.clearing_radius_m)
        return dict(voxels_updated=int(hits + n_new), voxels_created=int(n_new),
                    voxels_evicted=int(evicted), voxels_refused=refused)

    # ------------------------------------------------------------------ read access
    def bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Where the map is: (min corner, max corner) in metres, float64 [3] each, spanning the
        outer faces of the extreme voxels (voxel (i, j, k) covers [i, i+1) * voxel_size_m per
        axis), so every voxel centre lies inside; None for an empty map."""
        if len(self.store) == 0:
            return None
        coords = np.asarray(self.store.coords(), np.int64)
        return coords.min(axis=0) * self.voxel_size_m, (coords.max(axis=0) + 1) * self.voxel_size_m

    def voxel_centers(self, xyz: np.ndarray) -> np.ndarray:
        """Centres (float32 [K,3] m) of int32 voxel coordinates [K,3]."""
        return ((xyz.astype(np.float64) + 0.5) * self.voxel_size_m).astype(np.float32)

    def voxel_arrays(self, index: np.ndarray | None = None) -> VoxelArrays:
        """Per-voxel arrays for the given voxel indices (all voxels if None)."""
        store = self.store
        sel = slice(None) if index is None else np.asarray(index, np.int64)
        post = softmax_rows(self.codec.decode(store.logp[sel] if index is None else np.take(store.logp, sel, axis=0)))
        labels = post.argmax(axis=1).astype(np.uint8)
        return VoxelArrays(centers=self.voxel_centers(store.coords(None if index is None else sel)),
                           labels=labels, confidence=post[np.arange(labels.size), labels],
                           observations=store.count[sel].copy(), colors=store.color[sel].copy(),
                           probabilities=post)

    def lookup(self, points_world: np.ndarray) -> np.ndarray:
        """Voxel index (int64, -1 where unmapped) of the voxel containing each point [N,3]."""
        pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        with np.errstate(invalid="ignore", over="ignore"):
            cells = np.floor(pts / self.voxel_size_m)   # float64: no int64 overflow for 1e18 m
            extent = np.asarray(EXTENT_VOXELS, np.float64)
            inside = np.all((cells >= -extent) & (cells < extent), axis=1)  # NaN: outside
        out = np.full(pts.shape[0], -1, np.int64)
        xyz = cells[inside].astype(np.int32)
        order = np.argsort(sort_keys(xyz), kind="stable")
        index, _ = self.store.find(xyz[order])
        res = np.empty_like(index)
        res[order] = index
        out[np.flatnonzero(inside)] = res
        return out

    def stats(self) -> MapStats:
        """O(1): voxels, occupied 8^3 blocks, bytes of every array (keys, index, block table)."""
        n = len(self.store)
        nbytes = self.store.nbytes
        return MapStats(voxels=n, blocks=int(self.store.block_keys.size), bytes=nbytes,
                        bytes_per_voxel=float(nbytes / n) if n else 0.0, frames=self.frames)

    # ------------------------------------------------------------------ queries
    def query(self, region: Region, **filters) -> RegionAnswer:
        """mapper.queries.query: region is a mapper.regions Box / OrientedBox / Sphere / Point;
        filters min_observations, min_confidence, return_voxels."""
        return queries.query(self, region, **filters)

    # shorthands that build the region (validated there, once)
    def query_aabb(self, min_xyz, max_xyz, **filters) -> RegionAnswer:
        return queries.query(self, Box(min_xyz, max_xyz), **filters)

    def query_obb(self, center, extent, rotation, **filters) -> RegionAnswer:
        return queries.query(self, OrientedBox(center, extent, rotation), **filters)

    def query_sphere(self, center, radius, **filters) -> RegionAnswer:
        return queries.query(self, Sphere(center, radius), **filters)

    def query_point(self, xyz, **filters) -> RegionAnswer:
        return queries.query(self, Point(xyz), **filters)

    def copy(self) -> "SemanticVoxelMap":
        """A copy whose store arrays are its own (the service copies under the session lock and
        encodes an export from the copy after releasing it)."""
        clone = copy.copy(self)
        clone.store = self.store.copy()
        return clone


def warm_up_kernels() -> float:
    """Compile (or load from the cache) every mapper kernel on a tiny frame: uint8 and float32
    stores, colour and none, probs smaller than depth, float32 and float64 depth, new and
    existing voxels. Returns the seconds it took. Call before serving the first frame."""
    t0 = time.perf_counter()
    k = Intrinsics(8, 6, 8.0, 8.0, 3.5, 2.5)
    depth = np.full((6, 8), 1.0, np.float32)
    probs = np.full((3, 3, 4), 1.0 / 3.0, np.float32)
    rgb = np.zeros((6, 8, 3), np.uint8)
    for storage in ("uint8", "float32"):
        m = SemanticVoxelMap(("a", "b", "c"), 0.05, log_storage=storage, measurement_confidence=0.9)
        for d, col in ((depth, rgb), (depth.astype(np.float64), None)):
            m.integrate_frame(d, probs, k, np.eye(4), color=col)
    insert_rows(np.zeros((2, 3), np.uint8), np.array([1]), np.ones((1, 3), np.uint8))
    return time.perf_counter() - t0
