"""What the sync and asyncio clients share: channel options (with the retry policy), call
metadata, request builders and response parsing. No I/O here."""
from __future__ import annotations

import json
import secrets
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

import grpc
import numpy as np

from matmap.client import images
from matmap.v1 import SESSION_HEADER, mapping_pb2, segmentation_pb2, types_pb2

E = types_pb2.Encoding
POSE_SOURCES = {"client": mapping_pb2.POSE_SOURCE_CLIENT, "odometry": mapping_pb2.POSE_SOURCE_ODOMETRY}
EXPORT_FORMATS = {"points_ply": mapping_pb2.EXPORT_FORMAT_POINTS_PLY, "mesh_ply": mapping_pb2.EXPORT_FORMAT_MESH_PLY,
                  "voxels_npz": mapping_pb2.EXPORT_FORMAT_VOXELS_NPZ}
DEFAULT_TIMEOUT_S = 60.0
DEFAULT_MAX_MESSAGE_BYTES = 64 * 1024 * 1024


@dataclass(frozen=True)
class RetryPolicy:
    """gRPC's own retry (the channel's service config): a call answered UNAVAILABLE is resent
    after an exponential, jittered backoff. UNAVAILABLE means the server did not do it
    (draining, model still loading, session moved to another replica), so a resend is safe; a
    stream is resent only while its first messages still fit gRPC's retry buffer."""

    max_attempts: int = 4
    initial_backoff_s: float = 0.1
    max_backoff_s: float = 2.0
    backoff_multiplier: float = 2.0
    codes: tuple[str, ...] = ("UNAVAILABLE",)

    def service_config(self) -> str:
        policy = {"maxAttempts": self.max_attempts, "initialBackoff": f"{self.initial_backoff_s}s",
                  "maxBackoff": f"{self.max_backoff_s}s", "backoffMultiplier": self.backoff_multiplier,
                  "retryableStatusCodes": list(self.codes)}
        names = [{"service": s} for s in ("matmap.v1.Segmentation", "matmap.v1.Mapping", "grpc.health.v1.Health")]
        return json.dumps({"methodConfig": [{"name": names, "retryPolicy": policy}]})


@dataclass
class TlsConfig:
    """Server CA (None = system roots), optional client cert/key for mTLS, and an optional
    server-name override for test certificates."""

    ca_file: Optional[Path] = None
    cert_file: Optional[Path] = None
    key_file: Optional[Path] = None
    server_name: Optional[str] = None


@dataclass
class Segmentation:
    labels: np.ndarray                   # uint8 [H, W], class index per pixel, input size
    probabilities: Optional[np.ndarray]  # float32 [C, h, w] at the working size, if requested
    confidence: Optional[np.ndarray]     # uint8 [H, W], max probability * 255, if requested
    class_fractions: np.ndarray          # float32 [C]
    response: segmentation_pb2.SegmentResponse


def message_size_options(max_message_bytes: int) -> list[tuple[str, Any]]:
    """Both directions' message cap, for channels and the server (gRPC's 4 MiB default is too
    small for RGB-D frames)."""
    return [("grpc.max_receive_message_length", max_message_bytes),
            ("grpc.max_send_message_length", max_message_bytes)]


def channel_options(max_message_bytes: int, retry: Optional[RetryPolicy],
                    tls: Optional[TlsConfig]) -> list[tuple[str, Any]]:
    options = message_size_options(max_message_bytes)
    if retry is not None and retry.max_attempts > 1:
        options += [("grpc.enable_retries", 1), ("grpc.service_config", retry.service_config())]
    else:
        options.append(("grpc.enable_retries", 0))
    if tls is not None and tls.server_name:
        options.append(("grpc.ssl_target_name_override", tls.server_name))
    return options


def credentials(tls: TlsConfig) -> grpc.ChannelCredentials:
    return grpc.ssl_channel_credentials(
        root_certificates=Path(tls.ca_file).read_bytes() if tls.ca_file else None,
        private_key=Path(tls.key_file).read_bytes() if tls.key_file else None,
        certificate_chain=Path(tls.cert_file).read_bytes() if tls.cert_file else None)


def tls_config(tls: TlsConfig | bool | None) -> Optional[TlsConfig]:
    if not tls:
        return None
    return tls if isinstance(tls, TlsConfig) else TlsConfig()


class CallOptions:
    """Metadata (bearer token, session routing header) and deadlines of one client."""

    def __init__(self, token: Optional[str], timeout_s: Optional[float]) -> None:
        self.token = token
        self.timeout_s = timeout_s

    def metadata(self, session_id: Optional[str] = None) -> list[tuple[str, str]]:
        metadata = []
        if self.token:
            metadata.append(("authorization", f"Bearer {self.token}"))
        if session_id:
            metadata.append((SESSION_HEADER, session_id))
        return metadata

    def kw(self, session_id: Optional[str] = None, timeout_s: Optional[float] = None, *,
           stream: bool = False) -> dict[str, Any]:
        """`timeout_s` (default: the client's) is a deadline for the whole call, so streams get
        none unless one is given: a mapping stream may run for hours (the server ends idle
        streams itself after stream_read_timeout_s)."""
        default = None if stream else self.timeout_s
        return {"metadata": self.metadata(session_id), "timeout": timeout_s if timeout_s is not None else default}


class Sequences:
    """Frame.sequence numbers: microseconds since the epoch, or the last one + 1, whichever is
    larger, so sequences increase per session and a restarted client does not reuse its
    predecessor's numbers (the server answers a seen sequence with its first answer)."""

    def __init__(self) -> None:
        self._last: dict[str, int] = {}
        self._lock = threading.Lock()

    def next(self, session_id: str) -> int:
        with self._lock:
            sequence = max(self._last.get(session_id, 0) + 1, time.time_ns() // 1000)
            self._last[session_id] = sequence
            return sequence


def new_session_id() -> str:
    """128 random bits: drawn by the client so even CreateSession is routed (x-matmap-session)
    to the replica that will own the session."""
    return secrets.token_hex(16)


def vec(xyz: Sequence[float]) -> types_pb2.Vector3:
    x, y, z = (float(v) for v in xyz)
    return types_pb2.Vector3(x=x, y=y, z=z)


def pose(matrix: Any) -> types_pb2.Pose:
    return types_pb2.Pose(matrix=[float(v) for v in np.asarray(matrix, np.float64).reshape(16)])


def intrinsics_message(intrinsics: Any) -> types_pb2.CameraIntrinsics:
    """From an object with width/height/fx/fy/cx/cy[/skew] attributes (e.g. the mapper's
    Intrinsics), a dict with those keys, or the proto itself."""
    if isinstance(intrinsics, types_pb2.CameraIntrinsics):
        return intrinsics
    get: Callable[..., Any] = intrinsics.get if isinstance(intrinsics, dict) else \
        (lambda k, d=None: getattr(intrinsics, k, d))
    return types_pb2.CameraIntrinsics(width=int(get("width")), height=int(get("height")), fx=float(get("fx")),
                                      fy=float(get("fy")), cx=float(get("cx")), cy=float(get("cy")),
                                      skew=float(get("skew", 0.0) or 0.0))


def segment_request(image: np.ndarray | types_pb2.Image, *, encoding: "types_pb2.Encoding" = E.ENCODING_RGB8,
                    with_crf: bool = True, return_probabilities: bool = False, return_confidence: bool = False,
                    working_size: Optional[tuple[int, int]] = None,
                    label_encoding: "types_pb2.Encoding" = E.ENCODING_LABELS_8UC1, sequence: int = 0,
                    timestamp_ns: int = 0) -> segmentation_pb2.SegmentRequest:
    msg = image if isinstance(image, types_pb2.Image) else images.color_image(image, encoding)
    options = segmentation_pb2.SegmentOptions(label_encoding=label_encoding, disable_crf=not with_crf,
                                              return_probabilities=return_probabilities,
                                              return_confidence=return_confidence)
    if working_size:
        options.working_width, options.working_height = working_size
    return segmentation_pb2.SegmentRequest(image=msg, options=options, sequence=sequence, timestamp_ns=timestamp_ns)


def segmentation(response: segmentation_pb2.SegmentResponse) -> Segmentation:
    probs = None
    if response.probabilities:
        probs = np.frombuffer(response.probabilities, "<f4").reshape(
            response.num_classes, response.probabilities_height, response.probabilities_width)
    confidence = None
    if response.HasField("confidence"):
        confidence = np.frombuffer(response.confidence.data, np.uint8).reshape(
            response.confidence.height, response.confidence.width)
    return Segmentation(labels=images.decode_labels(response.labels), probabilities=probs, confidence=confidence,
                        class_fractions=np.asarray(response.class_fractions, np.float32), response=response)


def create_session_request(intrinsics: Any, *, session_id: str, voxel_size_m: float = 0.02,
                           min_depth_m: float = 0.1, max_depth_m: float = 4.0, pose_source: str = "client",
                           max_voxels: int = 0, name: str = "", **config: Any) -> mapping_pb2.CreateSessionRequest:
    cfg = mapping_pb2.SessionConfig(intrinsics=intrinsics_message(intrinsics), voxel_size_m=voxel_size_m,
                                    min_depth_m=min_depth_m, max_depth_m=max_depth_m,
                                    pose_source=POSE_SOURCES[pose_source], max_voxels=max_voxels, name=name,
                                    **config)
    return mapping_pb2.CreateSessionRequest(config=cfg, session_id=session_id)


def frame_request(session_id: str, rgb: np.ndarray | types_pb2.Image, depth: np.ndarray | types_pb2.Image, *,
                  camera_to_world: Any = None, depth_scale: float = 1000.0,
                  color_encoding: "types_pb2.Encoding" = E.ENCODING_RGB8, depth_encoding: Optional["types_pb2.Encoding"] = None,
                  return_labels: bool = False, sequence: int = 0,
                  timestamp_ns: int = 0, segment_options: Optional[segmentation_pb2.SegmentOptions] = None,
                  frame_id: str = "", camera: str = "", world_frame_id: str = ""
                  ) -> mapping_pb2.IntegrateFrameRequest:
    """depth: uint16 raw units (depth_scale per metre) or float32 metres. frame_id: the camera's
    optical frame (ROS header.frame_id); world_frame_id: the frame camera_to_world is in (must be
    the session's world frame when set); camera: a NamedCamera of the session (empty = default)."""
    color_msg = rgb if isinstance(rgb, types_pb2.Image) else images.color_image(rgb, color_encoding)
    depth_msg = depth if isinstance(depth, types_pb2.Image) else \
        images.depth_image(np.asarray(depth), depth_encoding, depth_scale)
    request = mapping_pb2.IntegrateFrameRequest(
        session_id=session_id, frame=types_pb2.Frame(color=color_msg, depth=depth_msg, sequence=sequence,
                                                     timestamp_ns=timestamp_ns, frame_id=frame_id, camera=camera),
        return_labels=return_labels)
    if camera_to_world is not None:
        request.camera_to_world.CopyFrom(pose(camera_to_world))
        request.camera_to_world.frame_id = world_frame_id
        request.camera_to_world.child_frame_id = frame_id
    if segment_options is not None:
        request.segment_options.CopyFrom(segment_options)
    return request


def box_request(min_xyz: Sequence[float], max_xyz: Sequence[float], **kw: Any) -> mapping_pb2.QueryRegionRequest:
    return mapping_pb2.QueryRegionRequest(box=mapping_pb2.AxisAlignedBox(min=vec(min_xyz), max=vec(max_xyz)), **kw)


def oriented_box_request(center: Sequence[float], extent: Sequence[float], rotation: Any,
                         **kw: Any) -> mapping_pb2.QueryRegionRequest:
    box = mapping_pb2.OrientedBox(center=vec(center), extent=vec(extent),
                                  rotation=[float(v) for v in np.asarray(rotation, np.float64).reshape(9)])
    return mapping_pb2.QueryRegionRequest(oriented_box=box, **kw)


def sphere_request(center: Sequence[float], radius: float, **kw: Any) -> mapping_pb2.QueryRegionRequest:
    return mapping_pb2.QueryRegionRequest(sphere=mapping_pb2.Sphere(center=vec(center), radius=radius), **kw)


def point_request(xyz: Sequence[float], **kw: Any) -> mapping_pb2.QueryRegionRequest:
    return mapping_pb2.QueryRegionRequest(point=vec(xyz), **kw)


def export_request(session_id: str, format: str, chunk_bytes: int) -> mapping_pb2.ExportMapRequest:
    if format not in EXPORT_FORMATS:
        raise ValueError(f"format must be one of {sorted(EXPORT_FORMATS)}, got {format!r}")
    return mapping_pb2.ExportMapRequest(session_id=session_id, format=EXPORT_FORMATS[format], chunk_bytes=chunk_bytes)


class ExportAssembler:
    """Checks an ExportMap stream's offsets and total while the chunks are appended."""

    def __init__(self) -> None:
        self.data = bytearray()
        self.total: Optional[int] = None

    def add(self, chunk: mapping_pb2.ExportChunk) -> None:
        if chunk.offset != len(self.data):
            raise IOError(f"export chunk at offset {chunk.offset}, expected {len(self.data)}")
        self.data += chunk.data
        self.total = chunk.total_bytes

    def finish(self, path: Optional[Path]) -> bytes:
        if self.total is not None and self.total != len(self.data):
            raise IOError(f"export truncated: {len(self.data)} of {self.total} bytes")
        data = bytes(self.data)
        if path is not None:
            Path(path).write_bytes(data)
        return data
