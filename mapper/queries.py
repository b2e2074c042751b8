"""Region queries: "what is in this region, and how sure?".

A voxel belongs to a region when its centre does. Candidates come from the sorted store's
box index (contiguous ranges per x slab), so a query touches only voxels near the region.

Answer semantics (RegionAnswer):
- voxel_count: voxels in the region that pass the filters (min_observations: observation
  count >= it; min_confidence: posterior of the voxel's MAP class >= it).
- per_class: for each class that is some voxel's MAP label, its voxel count, volume
  (count x voxel_size^3, m^3) and mean posterior of that class over those voxels; sorted by
  count, largest first.
- dominant_class: the class with the most voxels; dominant_confidence: the mean over all
  region voxels of P(dominant class) (how likely a random voxel in the region is that material).
- mean_entropy: mean Shannon entropy of the voxel posteriors, in nats (0 = certain,
  ln C = uniform).

Regions of any finite size are answered exactly: a region is clamped to the map's extent
(SemanticVoxelMap.extent_m) in float64 before any integer voxel arithmetic, so a box of
+-1e18 m or a sphere of radius 1e300 holds every voxel it covers (no int64 overflow), and a
region wholly outside the extent holds none.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from matmap.mapper.geometry import check_rotation
from matmap.mapper.voxel_store import EXTENT_VOXELS


@dataclass(frozen=True)
class ClassStat:
    class_index: int
    class_name: str
    voxel_count: int
    volume_m3: float
    mean_posterior: float


@dataclass
class RegionAnswer:
    voxel_count: int
    per_class: list
    dominant_class: int | None
    dominant_class_name: str | None
    dominant_confidence: float
    mean_entropy: float
    voxels: object | None = None  # mapper.voxel_map.VoxelArrays when return_voxels=True

    @property
    def volume_m3(self) -> float:
        return float(sum(c.volume_m3 for c in self.per_class))


def _vec(value, name: str, n: int = 3) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64).reshape(-1)
    if v.size != n or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be {n} finite numbers, got {value!r}")
    return v


def _candidates(vmap, lo_m: np.ndarray, hi_m: np.ndarray) -> np.ndarray:
    """Voxel indices whose centre lies in the metric box [lo_m, hi_m]."""
    vs = vmap.voxel_size_m
    # clamped in float64 first: voxel indices beyond the extent name no voxel, and 1e18 m / vs
    # would overflow int64 (it used to wrap to a negative index and answer 0 voxels)
    limit = np.asarray(EXTENT_VOXELS, np.float64) + 1.0
    with np.errstate(over="ignore", invalid="ignore"):
        lo = np.clip(np.ceil(np.asarray(lo_m, np.float64) / vs - 0.5 - 1e-9), -limit, limit)
        hi = np.clip(np.floor(np.asarray(hi_m, np.float64) / vs - 0.5 + 1e-9), -limit, limit)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):  # NaN from inf - inf: no region
        return np.zeros(0, np.int64)
    return vmap.store.box_indices(lo.astype(np.int64), hi.astype(np.int64))


def _answer(vmap, idx: np.ndarray, *, min_observations: int, min_confidence: float,
            return_voxels: bool) -> RegionAnswer:
    if min_observations < 0:
        raise ValueError(f"min_observations must be >= 0, got {min_observations!r}")
    if not (0.0 <= min_confidence <= 1.0):
        raise ValueError(f"min_confidence must be in [0, 1], got {min_confidence!r}")
    store = vmap.store
    if min_observations > 1 and idx.size:
        idx = idx[store.count[idx] >= min_observations]
    c = vmap.num_classes
    if idx.size == 0:
        return RegionAnswer(0, [], None, None, 0.0, 0.0, vmap.voxel_arrays(idx) if return_voxels else None)
    # posteriors from log-probabilities l (shifted so max l = 0): p = exp(l) / Z,
    # confidence of the MAP class = 1 / Z, entropy = log Z - sum p l
    logp = vmap.codec.decode(np.take(store.logp, idx, axis=0))
    if vmap.codec.kind == "float32":
        logp = logp - logp.max(axis=1, keepdims=True)
    e = np.exp(logp)
    z = e.sum(axis=1)
    conf = 1.0 / z
    if min_confidence > 0:
        keep = conf >= min_confidence
        idx, logp, e, z, conf = idx[keep], logp[keep], e[keep], z[keep], conf[keep]
        if idx.size == 0:
            return RegionAnswer(0, [], None, None, 0.0, 0.0, vmap.voxel_arrays(idx) if return_voxels else None)
    labels = logp.argmax(axis=1)
    post = e / z[:, None]
    ent = np.log(z) - np.einsum("ij,ij->i", post, logp)
    n = int(idx.size)
    counts = np.bincount(labels, minlength=c)
    conf_sum = np.bincount(labels, weights=conf, minlength=c)
    vol = vmap.voxel_size_m ** 3
    present = np.flatnonzero(counts)
    present = present[np.argsort(-counts[present], kind="stable")]
    per_class = [ClassStat(int(k), vmap.class_names[k], int(counts[k]), float(counts[k] * vol),
                           float(conf_sum[k] / counts[k])) for k in present]
    dominant = per_class[0].class_index
    return RegionAnswer(n, per_class, dominant, vmap.class_names[dominant],
                        float(post[:, dominant].mean()), float(ent.mean()),
                        vmap.voxel_arrays(idx) if return_voxels else None)


def query_aabb(vmap, min_xyz, max_xyz, *, min_observations: int = 1, min_confidence: float = 0.0,
               return_voxels: bool = False) -> RegionAnswer:
    """Axis-aligned box [min_xyz, max_xyz] in metres (world frame)."""
    lo, hi = _vec(min_xyz, "min_xyz"), _vec(max_xyz, "max_xyz")
    if np.any(lo > hi):
        raise ValueError(f"min_xyz must be <= max_xyz per axis, got {lo.tolist()} > {hi.tolist()}")
    return _answer(vmap, _candidates(vmap, lo, hi), min_observations=min_observations,
                   min_confidence=min_confidence, return_voxels=return_voxels)


def query_obb(vmap, center, extent, rotation, *, min_observations: int = 1,
              min_confidence: float = 0.0, return_voxels: bool = False) -> RegionAnswer:
    """Oriented box: centre (m), extent = full side lengths (m, as Open3D's
    OrientedBoundingBox), rotation 3x3 box-to-world (columns are the box axes)."""
    c, ext = _vec(center, "center"), _vec(extent, "extent")
    if np.any(ext < 0):
        raise ValueError(f"extent must be >= 0 side lengths in metres, got {ext.tolist()}")
    r = check_rotation(rotation, "rotation")   # the service's tolerance too (one ROTATION_TOLERANCE)
    with np.errstate(over="ignore", invalid="ignore"):
        half = np.abs(r) @ (ext / 2)
    idx = _candidates(vmap, c - half, c + half)
    if idx.size:
        d = vmap._centers(vmap.store.coords(idx)).astype(np.float64) - c
        inside = np.ones(idx.size, bool)
        for j in range(3):  # box axis j: |d . r[:, j]| <= ext_j / 2 (no BLAS: thin matmuls stall on busy CPUs)
            proj = d[:, 0] * r[0, j] + d[:, 1] * r[1, j] + d[:, 2] * r[2, j]
            inside &= np.abs(proj) <= ext[j] / 2 + 1e-9
        idx = idx[inside]
    return _answer(vmap, idx, min_observations=min_observations, min_confidence=min_confidence,
                   return_voxels=return_voxels)


def query_sphere(vmap, center, radius, *, min_observations: int = 1, min_confidence: float = 0.0,
                 return_voxels: bool = False) -> RegionAnswer:
    """Ball of `radius` metres around `center`."""
    c = _vec(center, "center")
    if not (np.isfinite(radius) and radius >= 0):
        raise ValueError(f"radius must be >= 0 metres, got {radius!r}")
    idx = _candidates(vmap, c - radius, c + radius)
    if idx.size:
        d2 = np.sum((vmap._centers(vmap.store.coords(idx)).astype(np.float64) - c) ** 2, axis=1)
        idx = idx[d2 <= radius * radius + 1e-12]
    return _answer(vmap, idx, min_observations=min_observations, min_confidence=min_confidence,
                   return_voxels=return_voxels)


def query_point(vmap, xyz, *, min_observations: int = 1, min_confidence: float = 0.0,
                return_voxels: bool = False) -> RegionAnswer:
    """The voxel containing the point xyz (m); voxel_count is 0 or 1."""
    p = _vec(xyz, "xyz")
    idx = vmap.lookup(p[None])
    idx = idx[idx >= 0]
    return _answer(vmap, idx, min_observations=min_observations, min_confidence=min_confidence,
                   return_voxels=return_voxels)
