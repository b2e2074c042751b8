"""Region queries: "what is in this region, and how sure?": `query(map, region)`.

Regions are the typed, validated mapper.regions dataclasses (Box, OrientedBox, Sphere, Point).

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

import math
from dataclasses import dataclass

import numpy as np

from matmap.mapper.errors import BadArgumentError
from matmap.mapper.regions import REGION_TYPES, Box, Point, Region
from matmap.mapper.keys import EXTENT_VOXELS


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


def check_filters(min_observations: int, min_confidence: float) -> tuple[int, float]:
    """The answer filters, checked once (BadArgumentError naming the field)."""
    if isinstance(min_observations, bool) or int(min_observations) != min_observations or min_observations < 0:
        raise BadArgumentError(f"must be an integer >= 0, got {min_observations!r}", "min_observations")
    confidence = float(min_confidence)
    if not (math.isfinite(confidence) and 0.0 <= confidence <= 1.0):
        raise BadArgumentError(f"must be in [0, 1], got {min_confidence!r}", "min_confidence")
    return int(min_observations), confidence


def query(vmap, region: Region, *, min_observations: int = 1, min_confidence: float = 0.0,
          return_voxels: bool = False) -> RegionAnswer:
    """What is in `region` (a mapper.regions type, already validated) and how sure."""
    if not isinstance(region, REGION_TYPES):
        raise BadArgumentError(f"must be one of Box, OrientedBox, Sphere, Point, got {type(region).__name__}",
                               "region")
    min_observations, min_confidence = check_filters(min_observations, min_confidence)
    if isinstance(region, Point):  # the voxel containing the point
        idx = vmap.lookup(region.xyz[None])
        idx = idx[idx >= 0]
    else:
        idx = _candidates(vmap, *region.bounds())
        if idx.size and not isinstance(region, Box):
            idx = idx[region.contains(vmap.voxel_centers(vmap.store.coords(idx)).astype(np.float64))]
    return _answer(vmap, idx, min_observations=min_observations, min_confidence=min_confidence,
                   return_voxels=return_voxels)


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
