"""Camera geometry: intrinsics with skew, depth decoding, back-projection (paper eq. 4).

Conventions: pixel (row, col) = (v, u); the pixel centre of column u is at u (OpenCV), so a
pixel's ray is K^-1 [u, v, 1]^T. Camera frame: x right, y down, z forward (metres).
Poses are camera-to-world 4x4 float64 matrices.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics with skew: u = fx*x + skew*y + cx, v = fy*y + cy (x = X/Z, y = Y/Z)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    skew: float = 0.0

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if int(value) != value or value <= 0:
                raise ValueError(f"intrinsics.{name} must be a positive integer, got {value!r}")
        for name in ("fx", "fy"):
            value = float(getattr(self, name))
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"intrinsics.{name} must be a positive finite focal length in pixels, got {value!r}")
        for name in ("cx", "cy", "skew"):
            if not np.isfinite(float(getattr(self, name))):
                raise ValueError(f"intrinsics.{name} must be finite, got {getattr(self, name)!r}")

    def matrix(self) -> np.ndarray:
        """The 3x3 float64 camera matrix K."""
        return np.array([[self.fx, self.skew, self.cx],
                         [0.0, self.fy, self.cy],
                         [0.0, 0.0, 1.0]], dtype=np.float64)

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """Intrinsics of the same camera resampled to width x height (pixel-centre aligned)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(width=int(width), height=int(height), fx=self.fx * sx, fy=self.fy * sy,
                          cx=(self.cx + 0.5) * sx - 0.5, cy=(self.cy + 0.5) * sy - 0.5,
                          skew=self.skew * sx)

    @classmethod
    def from_matrix(cls, matrix, width: int, height: int) -> "Intrinsics":
        k = np.asarray(matrix, dtype=np.float64)
        if k.shape != (3, 3):
            raise ValueError(f"intrinsic matrix must be 3x3, got shape {k.shape}")
        return cls(width=int(width), height=int(height), fx=float(k[0, 0]), fy=float(k[1, 1]),
                   cx=float(k[0, 2]), cy=float(k[1, 2]), skew=float(k[0, 1]))

    @classmethod
    def from_json(cls, path: str | Path) -> "Intrinsics":
        """Read an Open3D PinholeCameraIntrinsic JSON (`intrinsic_matrix` is column-major)."""
        data = json.loads(Path(path).read_text())
        try:
            values = np.asarray(data["intrinsic_matrix"], dtype=np.float64)
            width, height = int(data["width"]), int(data["height"])
        except KeyError as exc:
            raise ValueError(f"{path}: intrinsics JSON lacks field {exc.args[0]!r}") from None
        if values.size != 9:
            raise ValueError(f"{path}: intrinsic_matrix must have 9 values, got {values.size}")
        return cls.from_matrix(values.reshape(3, 3).T, width, height)

    def to_open3d(self):
        """An `o3d.camera.PinholeCameraIntrinsic` (Open3D has no skew: refuses a skewed camera)."""
        import open3d as o3d
        if self.skew != 0.0:
            raise ValueError("Open3D intrinsics have no skew term; intrinsics.skew must be 0 here")
        return o3d.camera.PinholeCameraIntrinsic(self.width, self.height, self.fx, self.fy, self.cx, self.cy)


def depth_to_metres(depth: np.ndarray, depth_scale: float = 1000.0) -> np.ndarray:
    """Decode a depth image to float32 metres [H,W]; invalid (0, NaN, inf, negative) -> 0.

    uint16 (16UC1) is divided by `depth_scale` (units per metre: 1000 for millimetres, 5000
    for TUM); float32/float64 (32FC1) is taken as metres already.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be a 2-D [H,W] image, got shape {depth.shape}")
    if depth.dtype == np.uint16:
        if not (np.isfinite(depth_scale) and depth_scale > 0):
            raise ValueError(f"depth_scale must be a positive number of units per metre, got {depth_scale!r}")
        return (depth.astype(np.float32) * np.float32(1.0 / depth_scale)).astype(np.float32)
    if depth.dtype in (np.float32, np.float64):
        out = depth.astype(np.float32, copy=True)
        out[~np.isfinite(out) | (out < 0)] = 0.0
        return out
    raise ValueError(f"depth dtype must be uint16 (16UC1) or float32 (32FC1 metres), got {depth.dtype}")


def check_pixel_selection(*, min_depth: float, max_depth: float, stride: int) -> None:
    """The argument checks of valid_pixels (shared with the compiled integrate path)."""
    if stride < 1 or int(stride) != stride:
        raise ValueError(f"stride must be a positive integer, got {stride!r}")
    if not (0 <= min_depth < max_depth):
        raise ValueError(f"need 0 <= min_depth < max_depth, got min_depth={min_depth}, max_depth={max_depth}")


def valid_pixels(depth_m: np.ndarray, *, min_depth: float, max_depth: float, stride: int = 1) -> np.ndarray:
    """Flat row-major indices (int64) of pixels on the stride grid with min_depth <= d <= max_depth."""
    check_pixel_selection(min_depth=min_depth, max_depth=max_depth, stride=stride)
    d = depth_m if stride == 1 else depth_m[::stride, ::stride]
    with np.errstate(invalid="ignore"):
        ok = (d >= min_depth) & (d <= max_depth)  # NaN compares False
    flat = np.flatnonzero(ok)
    if stride == 1:
        return flat
    w_sub = d.shape[1]
    return (flat // w_sub) * stride * depth_m.shape[1] + (flat % w_sub) * stride


def back_project(depth_m: np.ndarray, intrinsics: Intrinsics, *, min_depth: float = 0.1,
                 max_depth: float = 4.0, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Back-project valid depth pixels into the camera frame (eq. 4 with the full K).

    depth_m: float32 [H,W] metres (see depth_to_metres). Returns (points_cam float32 [N,3],
    pixels int32 [N,2] as (row, col)) in row-major pixel order, so colour and per-pixel class
    probabilities can be gathered with the same indices.
    """
    depth_m = np.asarray(depth_m)
    if depth_m.ndim != 2:
        raise ValueError(f"depth_m must be [H,W], got shape {depth_m.shape}")
    if depth_m.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(f"depth_m shape {depth_m.shape} does not match intrinsics "
                         f"{intrinsics.height}x{intrinsics.width} (height x width)")
    flat = valid_pixels(depth_m, min_depth=min_depth, max_depth=max_depth, stride=stride)
    points = _rays_times_depth(flat, depth_m, intrinsics)
    rows, cols = np.divmod(flat, depth_m.shape[1])
    return points, np.stack([rows, cols], axis=1).astype(np.int32)


@lru_cache(maxsize=8)
def ray_table(k: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Normalised ray coordinates (x/z, y/z) of every pixel, float32 [H*W] each (K^-1 with skew)."""
    rows, cols = np.divmod(np.arange(k.width * k.height), k.width)
    y_n = (rows - k.cy) / k.fy
    x_n = (cols - k.cx - k.skew * y_n) / k.fx
    return x_n.astype(np.float32), y_n.astype(np.float32)


def _rays_times_depth(flat: np.ndarray, depth_m: np.ndarray, k: Intrinsics) -> np.ndarray:
    x_n, y_n = ray_table(k)
    z = depth_m.ravel()[flat].astype(np.float32, copy=False)
    out = np.empty((flat.size, 3), dtype=np.float32)
    np.multiply(x_n[flat], z, out=out[:, 0])
    np.multiply(y_n[flat], z, out=out[:, 1])
    out[:, 2] = z
    return out


def project(points_cam: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """Project camera-frame points [N,3] to float64 pixel coordinates [N,2] as (u, v)."""
    p = np.asarray(points_cam, dtype=np.float64)
    x, y = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
    return np.stack([intrinsics.fx * x + intrinsics.skew * y + intrinsics.cx,
                     intrinsics.fy * y + intrinsics.cy], axis=1)


def check_pose(camera_to_world, name: str = "camera_to_world") -> np.ndarray:
    """Validate a rigid 4x4 pose; returns it as float64."""
    t = np.asarray(camera_to_world, dtype=np.float64)
    if t.shape != (4, 4):
        raise ValueError(f"{name} must be a 4x4 matrix, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"{name} contains NaN or inf")
    if not np.allclose(t[3], [0, 0, 0, 1], atol=1e-6):
        raise ValueError(f"{name} last row must be [0, 0, 0, 1], got {t[3].tolist()}")
    r = t[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-3) or np.linalg.det(r) < 0:
        raise ValueError(f"{name} rotation block is not a proper rotation (R R^T != I or det < 0)")
    return t


def transform_points(points: np.ndarray, camera_to_world: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to float points [N,3]; returns float32 [N,3]."""
    t = np.asarray(camera_to_world, dtype=np.float64)
    r = t[:3, :3].astype(np.float32)
    return (np.asarray(points, dtype=np.float32) @ r.T + t[:3, 3].astype(np.float32)).astype(np.float32)
