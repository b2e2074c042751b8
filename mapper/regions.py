"""Typed query regions: `Box`, `OrientedBox`, `Sphere`, `Point` (metres, world frame).

Why types: a region used to travel as a string kind plus keyword arguments, dispatched with
getattr and validated twice with two tolerances. Now a region is validated once, when it is
built (BadGeometryError naming the field, as the service's QueryRegionRequest names it:
`box.max`, `sphere.radius`, `oriented_box.rotation`, ...; the rotation through
geometry.check_rotation, the one ROTATION_TOLERANCE), and each type knows its own candidate
bound (`bounds`) and exact membership (`contains`), which mapper.queries.query uses.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Union

import numpy as np

from matmap.mapper.errors import BadGeometryError
from matmap.mapper.geometry import check_rotation

_EPS = 1e-9   # metres: a voxel centre on a region's surface is inside


def _vec(value, field: str) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64).reshape(-1)
    if v.size != 3 or not np.all(np.isfinite(v)):
        raise BadGeometryError(f"must be 3 finite numbers (x, y, z metres), got {np.asarray(value).tolist()!r}", field)
    v.setflags(write=False)
    return v


def _set(obj, **values) -> None:
    for name, value in values.items():
        object.__setattr__(obj, name, value)


@dataclass(frozen=True)
class Box:
    """Axis-aligned box [min, max] (per axis min <= max)."""

    min: np.ndarray
    max: np.ndarray

    def __post_init__(self) -> None:
        lo, hi = _vec(self.min, "box.min"), _vec(self.max, "box.max")
        if np.any(lo > hi):
            raise BadGeometryError(f"must be >= box.min on every axis, got min {lo.tolist()} max {hi.tolist()}",
                                   "box.max")
        _set(self, min=lo, max=hi)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.min, self.max

    def contains(self, centers: np.ndarray) -> np.ndarray:
        return np.ones(centers.shape[0], bool)  # the bounds are the box


@dataclass(frozen=True)
class OrientedBox:
    """Oriented box: centre, extent = full side lengths (as Open3D's OrientedBoundingBox),
    rotation 3x3 box-to-world (its columns are the box axes)."""

    center: np.ndarray
    extent: np.ndarray
    rotation: np.ndarray

    def __post_init__(self) -> None:
        center, extent = _vec(self.center, "oriented_box.center"), _vec(self.extent, "oriented_box.extent")
        if np.any(extent < 0):
            raise BadGeometryError(f"must be >= 0 side lengths in metres, got {extent.tolist()}", "oriented_box.extent")
        rotation = np.asarray(self.rotation, np.float64)
        if rotation.size != 9:
            raise BadGeometryError(f"needs 9 values (row-major 3x3), got {rotation.size}", "oriented_box.rotation")
        rotation = check_rotation(rotation.reshape(3, 3), "oriented_box.rotation").copy()
        rotation.setflags(write=False)
        _set(self, center=center, extent=extent, rotation=rotation)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        with np.errstate(over="ignore", invalid="ignore"):
            half = np.abs(self.rotation) @ (self.extent / 2)
        return self.center - half, self.center + half

    def contains(self, centers: np.ndarray) -> np.ndarray:
        d = centers - self.center
        r, half = self.rotation, self.extent / 2
        inside = np.ones(d.shape[0], bool)
        for j in range(3):  # box axis j: |d . r[:, j]| <= ext_j / 2 (no BLAS: thin matmuls stall on busy CPUs)
            proj = d[:, 0] * r[0, j] + d[:, 1] * r[1, j] + d[:, 2] * r[2, j]
            inside &= np.abs(proj) <= half[j] + _EPS
        return inside


@dataclass(frozen=True)
class Sphere:
    """Ball of `radius` metres around `center`."""

    center: np.ndarray
    radius: float

    def __post_init__(self) -> None:
        center = _vec(self.center, "sphere.center")
        try:
            radius = float(self.radius)
        except (TypeError, ValueError):
            raise BadGeometryError(f"must be a number of metres, got {self.radius!r}", "sphere.radius") from None
        if not (math.isfinite(radius) and radius >= 0):
            raise BadGeometryError(f"must be finite and >= 0 metres, got {radius}", "sphere.radius")
        _set(self, center=center, radius=radius)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.center - self.radius, self.center + self.radius

    def contains(self, centers: np.ndarray) -> np.ndarray:
        return np.sum((centers - self.center) ** 2, axis=1) <= self.radius * self.radius + 1e-12


@dataclass(frozen=True)
class Point:
    """The voxel containing `xyz` (answers 0 or 1 voxels)."""

    xyz: np.ndarray

    def __post_init__(self) -> None:
        _set(self, xyz=_vec(self.xyz, "point"))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.xyz, self.xyz

    def contains(self, centers: np.ndarray) -> np.ndarray:
        return np.ones(centers.shape[0], bool)


Region = Union[Box, OrientedBox, Sphere, Point]
REGION_TYPES = (Box, OrientedBox, Sphere, Point)


def voxel_bound(region: Region, voxel_size_m: float) -> float:
    """Upper bound on the voxels the region can hold (its bounding box in voxels; inf if huge),
    for pricing a query before any work."""
    if isinstance(region, Point):
        return 1.0
    lo, hi = region.bounds()
    with np.errstate(over="ignore", invalid="ignore"):
        cells = np.prod(np.floor((hi - lo) / voxel_size_m) + 1.0)
    return float(cells) if math.isfinite(cells) else math.inf
