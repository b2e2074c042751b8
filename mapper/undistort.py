"""Lens distortion: rectify colour and depth images to the pinhole camera K (OpenCV).

Why: the mapper back-projects with a pinhole model; a camera with radial/tangential distortion
(ROS CameraInfo distortion_model plumb_bob = k1 k2 p1 p2 k3, rational_polynomial = k1 k2 p1 p2
k3 k4 k5 k6) puts points at the wrong place near the image borders unless the images are
rectified first. The rectified image has the same size and the same K (newCameraMatrix = K),
so the session's intrinsics stay what the client sent. Depth is remapped edge-aware (bilinear on
smooth surfaces, nearest-neighbour across depth edges and next to invalid pixels: interpolating
across an edge would invent depths between surfaces); pixels that map from outside the image
become 0 (invalid). The remap tables are computed once per camera.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

# distortion model name -> number of coefficients OpenCV reads in that order
MODELS = {"plumb_bob": 5, "rational_polynomial": 8}
NONE_MODELS = {"", "none"}


@dataclass(frozen=True)
class Distortion:
    model: str                      # "plumb_bob" or "rational_polynomial"
    coefficients: tuple[float, ...]

    @property
    def is_identity(self) -> bool:
        return not any(self.coefficients)


def distortion(model: str, coefficients) -> Distortion | None:
    """A checked Distortion, or None for no distortion (empty model or all coefficients 0).

    ValueError names the problem: unknown model, wrong number of coefficients, non-finite."""
    name = (model or "").strip().lower()
    values = tuple(float(v) for v in coefficients)
    if name in NONE_MODELS:
        if any(values):
            raise ValueError(f"distortion coefficients {values} given without a distortion model "
                             f"(use one of {sorted(MODELS)})")
        return None
    if name not in MODELS:
        raise ValueError(f"distortion model {model!r} is not supported (use {sorted(MODELS)}, or rectified images)")
    if len(values) != MODELS[name]:
        raise ValueError(f"distortion model {name} takes {MODELS[name]} coefficients, got {len(values)}")
    if not all(np.isfinite(values)):
        raise ValueError(f"distortion coefficients must be finite, got {values}")
    d = Distortion(name, values)
    return None if d.is_identity else d


@lru_cache(maxsize=16)
def _maps(k: tuple[float, ...], width: int, height: int, d: Distortion) -> tuple[np.ndarray, np.ndarray]:
    K = np.asarray(k, np.float64).reshape(3, 3)
    return cv2.initUndistortRectifyMap(K, np.asarray(d.coefficients, np.float64), None, K, (width, height),
                                       cv2.CV_32FC1)


def _table(K: np.ndarray, shape: tuple[int, int], d: Distortion):
    return _maps(tuple(float(v) for v in np.asarray(K, np.float64).reshape(9)), int(shape[1]), int(shape[0]), d)


def rectify_color(rgb: np.ndarray, K: np.ndarray, d: Distortion | None) -> np.ndarray:
    """The colour image as the pinhole camera K would see it (bilinear; outside = black)."""
    if d is None:
        return rgb
    map_x, map_y = _table(K, rgb.shape[:2], d)
    return cv2.remap(rgb, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


# linear depth is used where its four taps are valid and agree with the nearest one within this
# fraction of the depth (a smooth surface); across a depth edge the nearest tap is kept
EDGE_RELATIVE = 0.02


def rectify_depth(depth_m: np.ndarray, K: np.ndarray, d: Distortion | None) -> np.ndarray:
    """Depth (float32 metres, 0 invalid) as the pinhole camera K would see it; outside = 0.

    Edge-aware: bilinear on smooth surfaces (nearest-neighbour alone moves every depth by up to
    half a pixel's slope), the nearest tap across depth edges and next to invalid pixels, so no
    depth between two surfaces is invented."""
    if d is None:
        return depth_m
    map_x, map_y = _table(K, depth_m.shape[:2], d)
    depth = np.ascontiguousarray(depth_m, np.float32)
    nearest = cv2.remap(depth, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    linear = cv2.remap(depth, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    valid = cv2.remap((depth > 0).astype(np.float32), map_x, map_y, cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    smooth = (valid >= 1.0 - 1e-6) & (np.abs(linear - nearest) <= EDGE_RELATIVE * nearest)
    return np.where(smooth, linear, nearest).astype(np.float32)


def distort_points_image(rgb_or_depth: np.ndarray, K: np.ndarray, d: Distortion, *, nearest: bool) -> np.ndarray:
    """The inverse, for tests and synthetic data: the image a camera with distortion d would
    record of a scene whose pinhole image (camera K) is given. Each distorted pixel looks up
    where its ray lands in the pinhole image (cv2.undistortPoints)."""
    h, w = rgb_or_depth.shape[:2]
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    K = np.asarray(K, np.float64)
    ideal = cv2.undistortPoints(pts, K, np.asarray(d.coefficients, np.float64), P=K).reshape(h, w, 2)
    return cv2.remap(rgb_or_depth, ideal[..., 0].astype(np.float32), ideal[..., 1].astype(np.float32),
                     cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
