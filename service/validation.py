"""Validation of request fields that are not images: intrinsics, poses, session configs,
regions, ids. Each check raises `InvalidArgument(field, problem)`, or the mapper's typed
error naming the field where the rule is the mapper's own (mapper.geometry: ONE rotation
tolerance, the focal-length and skew bounds, the map's extent), which service.errors maps
once; nothing here has effects, so handlers validate a whole request before touching any map.
"""
from __future__ import annotations

import math
import re

import numpy as np

from matmap.client._common import pose as client_pose
from matmap.mapper import geometry
from matmap.mapper.geometry import ROTATION_TOLERANCE  # noqa: F401 (the one tolerance, shared with the mapper)
from matmap.mapper.config import FRAME_DEFAULTS, MAP_DEFAULTS, FrameConfig, MapConfig
from matmap.mapper.queries import check_filters
from matmap.mapper.regions import Box, OrientedBox, Point, Region, Sphere
from matmap.mapper.keys import EXTENT_VOXELS
from matmap.v1 import mapping_pb2, segmentation_pb2, types_pb2
from matmap.service.errors import InvalidArgument

SESSION_ID_RE = re.compile(r"^[0-9a-f]{32}$")

# Defaults applied to zero-valued SessionConfig fields (proto3 cannot tell unset from 0): the
# mapper's, mapper.config.MapConfig / FrameConfig (the one source of map defaults).
DEFAULT_VOXEL_SIZE_M = MAP_DEFAULTS.voxel_size_m
DEFAULT_MIN_DEPTH_M = FRAME_DEFAULTS.min_depth_m
DEFAULT_MAX_DEPTH_M = FRAME_DEFAULTS.max_depth_m
DEFAULT_MEASUREMENT_CONFIDENCE = MAP_DEFAULTS.measurement_confidence
DEFAULT_PROBABILITY_FLOOR = MAP_DEFAULTS.probability_floor


def _finite(value: float, field: str) -> float:
    if not math.isfinite(value):
        raise InvalidArgument(field, f"must be finite, got {value}")
    return value


def intrinsics(msg: types_pb2.CameraIntrinsics, field: str, max_pixels: int) -> types_pb2.CameraIntrinsics:
    """Pinhole intrinsics: positive size within max_pixels, principal point inside the image,
    and the mapper's bounds (geometry.check_intrinsic_values: focal lengths 0.04..1e4 x the
    image side, |skew| <= fx), so a camera accepted here is one the mapper accepts."""
    if msg.width == 0 or msg.height == 0:
        raise InvalidArgument(f"{field}.width", f"width and height must be > 0, got {msg.width}x{msg.height}")
    if msg.width * msg.height > max_pixels:
        raise InvalidArgument(f"{field}.width", f"{msg.width}x{msg.height} exceeds the pixel limit {max_pixels}")
    for name in ("fx", "fy"):
        value = getattr(msg, name)
        if not math.isfinite(value) or value <= 0:
            raise InvalidArgument(f"{field}.{name}", f"focal length must be finite and > 0, got {value}")
    for name, limit in (("cx", msg.width), ("cy", msg.height)):
        value = _finite(getattr(msg, name), f"{field}.{name}")
        if not 0 <= value <= limit:
            raise InvalidArgument(f"{field}.{name}", f"principal point {value} outside [0, {limit}]")
    _finite(msg.skew, f"{field}.skew")
    geometry.check_intrinsic_values(msg.width, msg.height, msg.fx, msg.fy, msg.cx, msg.cy, msg.skew, field)
    return msg


def pose(msg: types_pb2.Pose, field: str) -> np.ndarray:
    """A rigid camera-to-world transform as float64 [4, 4]: 16 finite values, last row
    0 0 0 1, R^T R = I and det R = +1 within ROTATION_TOLERANCE (mapper.geometry.check_pose,
    the very check the mapper applies; its BadGeometryError names `<field>.matrix`). The
    translation bound depends on the session (SemanticVoxelMap.check_camera)."""
    values = list(msg.matrix)
    if len(values) != 16:
        raise InvalidArgument(f"{field}.matrix", f"needs 16 values (row-major 4x4), got {len(values)}")
    return geometry.check_pose(np.asarray(values, np.float64).reshape(4, 4), f"{field}.matrix")


def pose_message(matrix: np.ndarray) -> types_pb2.Pose:
    """float64 4x4 -> Pose (row-major): the client's conversion (matmap.client), one copy."""
    return client_pose(matrix)


def session_config(config: mapping_pb2.SessionConfig, *, max_pixels: int, max_voxels_cap: int,
                   num_classes: int,
                   default_measurement_confidence: float = DEFAULT_MEASUREMENT_CONFIDENCE) -> mapping_pb2.SessionConfig:
    """A copy of `config` with defaults filled in, or InvalidArgument naming the bad field.
    `default_measurement_confidence`: the model's own (service.model_knowledge), used when the
    client sends 0."""
    out = mapping_pb2.SessionConfig()
    out.CopyFrom(config)
    if not config.HasField("intrinsics"):
        raise InvalidArgument("config.intrinsics", "required (the depth camera's pinhole model)")
    intrinsics(config.intrinsics, "config.intrinsics", max_pixels)
    out.voxel_size_m = _range(config.voxel_size_m or DEFAULT_VOXEL_SIZE_M, "config.voxel_size_m", 0.001, 1.0)
    out.min_depth_m = _range(config.min_depth_m or DEFAULT_MIN_DEPTH_M, "config.min_depth_m", 0.0, 100.0)
    out.max_depth_m = _range(config.max_depth_m or DEFAULT_MAX_DEPTH_M, "config.max_depth_m", 0.0, 100.0)
    if out.min_depth_m >= out.max_depth_m:
        raise InvalidArgument("config.max_depth_m", f"must exceed min_depth_m ({out.min_depth_m}), got {out.max_depth_m}")
    _check_reach_fits(config.intrinsics, out.voxel_size_m, out.max_depth_m)
    if config.pose_source not in mapping_pb2.PoseSource.values():
        raise InvalidArgument("config.pose_source", f"unknown value {config.pose_source}")
    if config.pose_source == mapping_pb2.POSE_SOURCE_UNSPECIFIED:
        out.pose_source = mapping_pb2.POSE_SOURCE_CLIENT
    if config.enable_tsdf and config.intrinsics.skew != 0:
        raise InvalidArgument("config.intrinsics.skew", "must be 0 with enable_tsdf (Open3D's TSDF has no skew)")
    if config.pose_source == mapping_pb2.POSE_SOURCE_ODOMETRY and config.intrinsics.skew != 0:
        raise InvalidArgument("config.intrinsics.skew", "must be 0 with pose_source ODOMETRY (Open3D odometry has no skew)")
    if config.max_voxels > max_voxels_cap:
        raise InvalidArgument("config.max_voxels", f"{config.max_voxels} exceeds this server's cap {max_voxels_cap}")
    out.max_voxels = config.max_voxels or max_voxels_cap
    conf = config.measurement_confidence or default_measurement_confidence
    if not (math.isfinite(conf) and 0 < conf <= 1):
        raise InvalidArgument("config.measurement_confidence", f"must be in (0, 1], got {conf}")
    out.measurement_confidence = conf
    floor = config.probability_floor or DEFAULT_PROBABILITY_FLOOR
    if not (math.isfinite(floor) and 0 < floor < 1.0 / num_classes):
        raise InvalidArgument("config.probability_floor", f"must be in (0, 1/{num_classes}), got {floor}")
    out.probability_floor = floor
    out.pixel_stride = config.pixel_stride or 1
    if out.pixel_stride > 64:
        raise InvalidArgument("config.pixel_stride", f"must be 1..64, got {config.pixel_stride}")
    if not math.isfinite(config.clearing_radius_m) or config.clearing_radius_m < 0:
        raise InvalidArgument("config.clearing_radius_m", f"must be >= 0 (0 = keep all), got {config.clearing_radius_m}")
    if len(config.name) > 256:
        raise InvalidArgument("config.name", f"at most 256 characters, got {len(config.name)}")
    return out


def map_config(config: mapping_pb2.SessionConfig) -> MapConfig:
    """mapper.config.MapConfig of a validated SessionConfig (the proto's zero = the default)."""
    return MapConfig(voxel_size_m=config.voxel_size_m, probability_floor=config.probability_floor,
                     measurement_confidence=config.measurement_confidence, max_voxels=int(config.max_voxels) or None,
                     clearing_radius_m=config.clearing_radius_m or None)


def frame_config(config: mapping_pb2.SessionConfig, max_tsdf_blocks: int | None = None) -> FrameConfig:
    """mapper.config.FrameConfig of a validated SessionConfig."""
    return FrameConfig(min_depth_m=config.min_depth_m, max_depth_m=config.max_depth_m,
                       pixel_stride=int(config.pixel_stride or 1), keyframes_only=bool(config.keyframes_only),
                       max_tsdf_blocks=max_tsdf_blocks)


def _check_reach_fits(k: types_pb2.CameraIntrinsics, voxel_size_m: float, max_depth_m: float) -> None:
    """A camera whose view (max_depth x its widest ray) is wider than the map's extent could
    never place a frame: refuse the config instead of every frame."""
    reach = max_depth_m * geometry.max_ray_norm(geometry.Intrinsics(k.width, k.height, k.fx, k.fy, k.cx, k.cy, k.skew))
    extent = min(EXTENT_VOXELS) * voxel_size_m
    if reach + 2 * voxel_size_m >= extent:
        raise InvalidArgument("config.max_depth_m", f"the camera sees up to {reach:.4g} m away (max_depth_m x its "
                                                    f"widest ray), beyond the map's extent +-{extent:.4g} m at "
                                                    f"voxel_size_m {voxel_size_m}; lower max_depth_m or raise voxel_size_m")


def _range(value: float, field: str, low: float, high: float) -> float:
    if not (math.isfinite(value) and low < value <= high):
        raise InvalidArgument(field, f"must be in ({low}, {high}], got {value}")
    return value


def session_id(value: str, field: str = "session_id") -> str:
    if not value:
        raise InvalidArgument(field, "required")
    if not SESSION_ID_RE.match(value):
        raise InvalidArgument(field, "must be 32 lowercase hex digits (a 128-bit id)")
    return value


def snapshot_id(value: str, field: str = "snapshot_id") -> str:
    """Snapshot ids name files, so only the exact id format passes (no path tricks)."""
    return session_id(value, field)


def region(request: mapping_pb2.QueryRegionRequest) -> Region:
    """The typed mapper.regions region of a QueryRegionRequest, and its filters checked
    (mapper.queries.check_filters); the region types validate themselves and name the
    request's fields (box.max, sphere.radius, ...; BadGeometryError -> INVALID_ARGUMENT)."""
    kind = request.WhichOneof("region")
    if kind is None:
        raise InvalidArgument("region", "one of box, oriented_box, sphere, point is required")
    check_filters(int(request.min_observations), float(request.min_confidence))
    if kind == "box":
        return Box(_xyz(request.box.min), _xyz(request.box.max))
    if kind == "oriented_box":
        box = request.oriented_box
        return OrientedBox(_xyz(box.center), _xyz(box.extent), list(box.rotation))
    if kind == "sphere":
        return Sphere(_xyz(request.sphere.center), request.sphere.radius)
    return Point(_xyz(request.point))


def _xyz(msg: types_pb2.Vector3) -> list[float]:
    return [msg.x, msg.y, msg.z]


def segment_options(options: segmentation_pb2.SegmentOptions, field: str = "options") -> None:
    if options.label_encoding not in (types_pb2.ENCODING_UNSPECIFIED, types_pb2.ENCODING_LABELS_8UC1, types_pb2.ENCODING_PNG):
        raise InvalidArgument(f"{field}.label_encoding", "must be LABELS_8UC1 or PNG")
    for name in ("working_width", "working_height"):
        value = getattr(options, name)
        if value and not 16 <= value <= 4096:
            raise InvalidArgument(f"{field}.{name}", f"must be 0 (server default) or 16..4096, got {value}")
