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

from matmap.mapper.errors import BadGeometryError, OutOfRangeError

# ONE tolerance for every rotation the service or the mapper accepts (poses, oriented boxes):
# max |R^T R - I| entry. float32 poses from robots carry ~1e-6 noise; 1e-3 is ~0.06 deg.
ROTATION_TOLERANCE = 1e-3
LAST_ROW_TOLERANCE = 1e-6
# Focal lengths in pixels, relative to the image side: fx >= 0.04 x width is a field of view
# under ~171 deg (no pinhole sees more); fx <= 1e4 x width one above ~0.006 deg. Outside these a
# ray table overflows the map (fx = 1e-300) or every pixel sees the same ray.
FOCAL_MIN_RATIO = 0.04
FOCAL_MAX_RATIO = 1e4


def check_intrinsic_values(width, height, fx, fy, cx, cy, skew, field: str = "intrinsics") -> None:
    """The shared intrinsics bounds (mapper.Intrinsics and the service's CreateSession):
    positive integer size, finite focal lengths within [FOCAL_MIN_RATIO, FOCAL_MAX_RATIO] x the
    image side, |skew| <= fx, principal point within one image size of the image. Raises
    BadGeometryError naming `<field>.<name>`."""
    for name, value in (("width", width), ("height", height)):
        if int(value) != value or value <= 0:
            raise BadGeometryError(f"must be a positive integer, got {value!r}", f"{field}.{name}")
    for name, value, side in (("fx", fx, width), ("fy", fy, height)):
        value = float(value)
        if not np.isfinite(value) or value <= 0:
            raise BadGeometryError(f"focal length must be finite and > 0 (pixels), got {value!r}", f"{field}.{name}")
        low, high = FOCAL_MIN_RATIO * side, FOCAL_MAX_RATIO * side
        if not low <= value <= high:
            raise BadGeometryError(f"focal length {value!r} px outside [{low:g}, {high:g}] "
                                   f"({FOCAL_MIN_RATIO:g}..{FOCAL_MAX_RATIO:g} x the image side {side})",
                                   f"{field}.{name}")
    for name, value, side in (("cx", cx, width), ("cy", cy, height), ("skew", skew, None)):
        value = float(value)
        if not np.isfinite(value):
            raise BadGeometryError(f"must be finite, got {value!r}", f"{field}.{name}")
        if side is not None and not -side <= value <= 2 * side:
            raise BadGeometryError(f"principal point {value!r} is more than one image size ({side} px) "
                                   f"outside the image", f"{field}.{name}")
    if abs(float(skew)) > float(fx):
        raise BadGeometryError(f"|skew| {float(skew)!r} exceeds fx {float(fx)!r} (axes under 45 deg apart)",
                               f"{field}.skew")


def check_rotation(rotation, field: str = "rotation") -> np.ndarray:
    """A finite proper rotation 3x3 (max |R^T R - I| <= ROTATION_TOLERANCE, det > 0) as float64;
    BadGeometryError naming `field` otherwise."""
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape != (3, 3):
        raise BadGeometryError(f"must be a 3x3 rotation matrix, got shape {r.shape}", field)
    if not np.all(np.isfinite(r)):
        raise BadGeometryError("contains NaN or infinity", field)
    error = float(np.abs(r.T @ r - np.eye(3)).max())
    if error > ROTATION_TOLERANCE:
        raise BadGeometryError(f"not rigid: rotation |R^T R - I| = {error:.3g} > {ROTATION_TOLERANCE}", field)
    if np.linalg.det(r) < 0:
        raise BadGeometryError("rotation has det -1 (a reflection, not a rotation)", field)
    return r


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
        check_intrinsic_values(self.width, self.height, self.fx, self.fy, self.cx, self.cy, self.skew)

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
        from matmap.mapper.open3d_runtime import load as load_open3d
        o3d = load_open3d()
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


def metres_to_depth_units(depth_m: np.ndarray, depth_scale: float = 1000.0) -> np.ndarray:
    """Inverse of depth_to_metres for 16UC1: uint16 [H,W] = round(metres x depth_scale) (1000:
    millimetres), NaN/inf/negative -> 0 (invalid), clipped to 65535. The one server-side copy
    (the light client has its own in matmap.client.images.depth_image)."""
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise ValueError(f"depth_scale must be a positive number of units per metre, got {depth_scale!r}")
    metres = np.nan_to_num(np.asarray(depth_m, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    return np.rint(np.clip(metres * depth_scale, 0.0, 65535.0)).astype(np.uint16)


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
    """Validate a rigid 4x4 pose (finite, last row 0 0 0 1, rotation within
    ROTATION_TOLERANCE); returns it as float64. BadGeometryError naming `name` otherwise."""
    t = np.asarray(camera_to_world, dtype=np.float64)
    if t.shape != (4, 4):
        raise BadGeometryError(f"must be a 4x4 matrix, got shape {t.shape}", name)
    if not np.all(np.isfinite(t)):
        raise BadGeometryError("contains NaN or infinity", name)
    if not np.allclose(t[3], [0, 0, 0, 1], rtol=0, atol=LAST_ROW_TOLERANCE):
        raise BadGeometryError(f"last row must be 0 0 0 1, got {t[3].tolist()}", name)
    check_rotation(t[:3, :3], name)
    return t


def max_ray_norm(k: "Intrinsics") -> float:
    """max over pixels of |K^-1 [u, v, 1]|: a point seen at depth d is at most d x this far from
    the camera. The norm is convex in (u, v), so the maximum is at a corner pixel (no ray table)."""
    best = 1.0
    for u in (0.0, k.width - 1.0):
        for v in (0.0, k.height - 1.0):
            y_n = (v - k.cy) / k.fy
            x_n = (u - k.cx - k.skew * y_n) / k.fx
            best = max(best, float(np.sqrt(1.0 + x_n * x_n + y_n * y_n)))
    return best


def check_reach(camera_to_world: np.ndarray, reach_m: float, extent_m, name: str = "camera_to_world") -> None:
    """Bounded translations: every point the camera can see (within reach_m of its centre) must
    lie inside the map's extent (+-extent_m[i] per axis, see SemanticVoxelMap.extent_m), i.e.
    |t_i| + reach_m <= extent_m[i]. OutOfRangeError naming `name` and the axis otherwise."""
    t = np.asarray(camera_to_world, np.float64)[:3, 3]
    extent = np.asarray(extent_m, np.float64)
    for i in range(3):
        limit = float(extent[i]) - reach_m
        if not abs(t[i]) <= limit:
            raise OutOfRangeError(f"translation {'xyz'[i]} = {t[i]:.6g} m is beyond the map's extent: "
                                  f"|{'xyz'[i]}| must be <= {max(limit, 0.0):.6g} m (the map spans +-{extent[i]:.6g} m "
                                  f"on {'xyz'[i]}, minus the camera's reach {reach_m:.4g} m)", name)


def transform_points(points: np.ndarray, camera_to_world: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to float points [N,3]; returns float32 [N,3]."""
    t = np.asarray(camera_to_world, dtype=np.float64)
    r = t[:3, :3].astype(np.float32)
    return (np.asarray(points, dtype=np.float32) @ r.T + t[:3, 3].astype(np.float32)).astype(np.float32)
