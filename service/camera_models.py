"""The session's camera model beyond the pinhole: lens distortion, checked and undone.

Why: the contract lets a client send unrectified images (CameraIntrinsics.distortion, ROS
plumb_bob / rational_polynomial); the server rectifies colour and depth to K with OpenCV
(mapper.undistort: same size, same K, depth nearest-neighbour) before segmenting and fusing, so
the map is the one the rectified images would give. A model or coefficient count the server
does not know is refused at CreateSession (INVALID_ARGUMENT naming the field).
"""
from __future__ import annotations

import numpy as np

from matmap.mapper.undistort import Distortion, distortion, rectify_color, rectify_depth
from matmap.service.errors import InvalidArgument
from matmap.v1 import types_pb2

_MODEL_NAMES = {types_pb2.DISTORTION_MODEL_UNSPECIFIED: "",
                types_pb2.DISTORTION_MODEL_PLUMB_BOB: "plumb_bob",
                types_pb2.DISTORTION_MODEL_RATIONAL_POLYNOMIAL: "rational_polynomial"}


def session_distortion(intrinsics: types_pb2.CameraIntrinsics, field: str = "config.intrinsics") -> Distortion | None:
    """The checked distortion of a session's intrinsics (None: rectified images)."""
    if not intrinsics.HasField("distortion"):
        return None
    d = intrinsics.distortion
    if d.model not in _MODEL_NAMES:
        raise InvalidArgument(f"{field}.distortion.model", f"unknown value {d.model}")
    coefficients = list(d.coefficients)
    if d.model == types_pb2.DISTORTION_MODEL_UNSPECIFIED:
        if any(coefficients):
            raise InvalidArgument(f"{field}.distortion.coefficients",
                                  "non-zero coefficients need a model (DISTORTION_MODEL_PLUMB_BOB or "
                                  "DISTORTION_MODEL_RATIONAL_POLYNOMIAL)")
        return None
    try:
        return distortion(_MODEL_NAMES[d.model], coefficients)
    except ValueError as exc:
        raise InvalidArgument(f"{field}.distortion.coefficients", str(exc)) from None


def rectify(rgb: np.ndarray, depth_m: np.ndarray, intrinsics: types_pb2.CameraIntrinsics,
            field: str = "config.intrinsics") -> tuple[np.ndarray, np.ndarray]:
    """(rgb, depth) rectified to the session's K; unchanged when the camera has no distortion.
    Colour of another size than the depth is rectified at its own size with K scaled to it."""
    d = session_distortion(intrinsics, field)
    if d is None:
        return rgb, depth_m
    k = np.array([[intrinsics.fx, intrinsics.skew, intrinsics.cx], [0, intrinsics.fy, intrinsics.cy], [0, 0, 1]],
                 np.float64)
    depth = rectify_depth(depth_m, k, d)
    if rgb.shape[:2] == depth_m.shape:
        return rectify_color(rgb, k, d), depth
    sx, sy = rgb.shape[1] / depth_m.shape[1], rgb.shape[0] / depth_m.shape[0]
    kc = np.array([[k[0, 0] * sx, k[0, 1] * sx, (k[0, 2] + 0.5) * sx - 0.5],
                   [0, k[1, 1] * sy, (k[1, 2] + 0.5) * sy - 0.5], [0, 0, 1]], np.float64)
    return rectify_color(rgb, kc, d), depth
