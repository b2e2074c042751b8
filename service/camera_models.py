"""The session's cameras beyond one pinhole: lens distortion (checked and undone) and
several named cameras per session (SessionConfig.cameras, Frame.camera).

Why: the contract lets a client send unrectified images (CameraIntrinsics.distortion, ROS
plumb_bob / rational_polynomial); the server rectifies colour and depth to K with OpenCV
(mapper.undistort: same size, same K, depth nearest-neighbour) before segmenting and fusing, so
the map is the one the rectified images would give. A model or coefficient count the server
does not know is refused at CreateSession (INVALID_ARGUMENT naming the field).

Named cameras share the session's map and world frame; each frame names its camera (empty =
the default camera, SessionConfig.intrinsics) and is checked, rectified and back-projected
with that camera's intrinsics. Odometry tracks one camera, so cameras need POSE_SOURCE_CLIENT.
"""
from __future__ import annotations

import numpy as np

from matmap.mapper.geometry import Intrinsics
from matmap.mapper.undistort import Distortion, distortion, rectify_color, rectify_depth
from matmap.service.errors import InvalidArgument
from matmap.v1 import mapping_pb2, types_pb2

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


def frame_camera(config: mapping_pb2.SessionConfig, name: str) -> types_pb2.CameraIntrinsics:
    """The intrinsics (with distortion) of the camera a frame names; "" = the default camera.
    An unknown name was refused before (integrate_stream.check_frame_ids)."""
    if not name:
        return config.intrinsics
    for camera in config.cameras:
        if camera.name == name:
            return camera.intrinsics
    raise InvalidArgument("frame.camera", f"{name!r} is not one of this session's cameras")


def frame_intrinsics(config: mapping_pb2.SessionConfig, name: str) -> Intrinsics | None:
    """The mapper's Intrinsics of a named camera; None for the default one (the pipeline's own)."""
    if not name:
        return None
    k = frame_camera(config, name)
    return Intrinsics(width=int(k.width), height=int(k.height), fx=k.fx, fy=k.fy, cx=k.cx, cy=k.cy, skew=k.skew)


def check_cameras(config: mapping_pb2.SessionConfig, max_pixels: int) -> None:
    """CreateSession: names unique and non-empty, each camera a valid pinhole (+ distortion),
    client poses only."""
    from matmap.service import validation

    names = set()
    for i, camera in enumerate(config.cameras):
        field = f"config.cameras[{i}]"
        if not camera.name or camera.name in names:
            raise InvalidArgument(f"{field}.name", f"must be a non-empty name used once, got {camera.name!r}")
        names.add(camera.name)
        if not camera.HasField("intrinsics"):
            raise InvalidArgument(f"{field}.intrinsics", "required")
        validation.intrinsics(camera.intrinsics, f"{field}.intrinsics", max_pixels)
        session_distortion(camera.intrinsics, f"{field}.intrinsics")
    if names and config.pose_source == mapping_pb2.POSE_SOURCE_ODOMETRY:
        raise InvalidArgument("config.cameras", "odometry tracks one camera: several cameras need "
                                                "pose_source POSE_SOURCE_CLIENT")
