"""Typed Python client of the matmap v1 API (numpy in, numpy/proto out).

    with MatmapClient("localhost:50051", token="...") as client:
        labels = client.segment(rgb).labels                      # uint8 [H, W]
        sid = client.create_session(intrinsics, voxel_size_m=0.02)
        client.integrate_frame(sid, rgb, depth_mm, camera_to_world=pose)
        answer = client.query_box(sid, [0, 0, 0], [1, 1, 1])

Every mapping call carries the metadata header `x-matmap-session: <session id>` so that a
consistent-hash balancer (deploy/) keeps one session on one replica; the client draws the
128-bit session id itself (CreateSessionRequest.session_id) so even CreateSession is routed
to the replica that will own the session. A bearer token goes in `authorization`.

Frames carry a `Frame.sequence` drawn by `next_sequence` (increasing per session, also across
client restarts), so resending the same request is safe: the server answers a processed
sequence with its first answer (`duplicate`) instead of fusing the frame twice.
`integrate_frame(..., retries=n)` resends on UNAVAILABLE / DEADLINE_EXCEEDED.
"""
from __future__ import annotations

import secrets
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator, Optional, Sequence

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

from matmap.v1 import mapping_pb2, mapping_pb2_grpc, segmentation_pb2, segmentation_pb2_grpc, types_pb2
from matmap.service import frames
from matmap.service.auth import SESSION_HEADER

E = types_pb2.Encoding
_POSE_SOURCES = {"client": mapping_pb2.CLIENT, "odometry": mapping_pb2.ODOMETRY}
_EXPORT_FORMATS = {"points_ply": mapping_pb2.POINTS_PLY, "mesh_ply": mapping_pb2.MESH_PLY,
                   "voxels_npz": mapping_pb2.VOXELS_NPZ}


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


def _vec(xyz: Sequence[float]) -> types_pb2.Vector3:
    x, y, z = (float(v) for v in xyz)
    return types_pb2.Vector3(x=x, y=y, z=z)


def _pose(matrix: Any) -> types_pb2.Pose:
    return types_pb2.Pose(matrix=[float(v) for v in np.asarray(matrix, np.float64).reshape(16)])


def intrinsics_message(intrinsics: Any) -> types_pb2.CameraIntrinsics:
    """From mapper.geometry.Intrinsics, a dict with width/height/fx/fy/cx/cy[/skew], or the proto."""
    if isinstance(intrinsics, types_pb2.CameraIntrinsics):
        return intrinsics
    get = intrinsics.get if isinstance(intrinsics, dict) else lambda k, d=None: getattr(intrinsics, k, d)
    return types_pb2.CameraIntrinsics(width=int(get("width")), height=int(get("height")), fx=float(get("fx")),
                                      fy=float(get("fy")), cx=float(get("cx")), cy=float(get("cy")),
                                      skew=float(get("skew", 0.0) or 0.0))


def _segmentation(response: segmentation_pb2.SegmentResponse) -> Segmentation:
    probs = None
    if response.probabilities:
        probs = np.frombuffer(response.probabilities, "<f4").reshape(
            response.num_classes, response.probabilities_height, response.probabilities_width)
    confidence = None
    if response.HasField("confidence"):
        confidence = np.frombuffer(response.confidence.data, np.uint8).reshape(
            response.confidence.height, response.confidence.width)
    return Segmentation(labels=frames.decode_labels(response.labels), probabilities=probs, confidence=confidence,
                        class_fractions=np.asarray(response.class_fractions, np.float32), response=response)


class MatmapClient:
    def __init__(self, target: str, *, token: Optional[str] = None, tls: TlsConfig | bool | None = None,
                 timeout_s: Optional[float] = 60.0, max_message_bytes: int = 64 * 1024 * 1024) -> None:
        options = [("grpc.max_receive_message_length", max_message_bytes),
                   ("grpc.max_send_message_length", max_message_bytes)]
        if tls:
            cfg = tls if isinstance(tls, TlsConfig) else TlsConfig()
            if cfg.server_name:
                options.append(("grpc.ssl_target_name_override", cfg.server_name))
            credentials = grpc.ssl_channel_credentials(
                root_certificates=Path(cfg.ca_file).read_bytes() if cfg.ca_file else None,
                private_key=Path(cfg.key_file).read_bytes() if cfg.key_file else None,
                certificate_chain=Path(cfg.cert_file).read_bytes() if cfg.cert_file else None)
            self.channel = grpc.secure_channel(target, credentials, options=options)
        else:
            self.channel = grpc.insecure_channel(target, options=options)
        self.timeout_s = timeout_s
        self._token = token
        self._sequences: dict[str, int] = {}
        self._sequence_lock = threading.Lock()
        self.segmentation = segmentation_pb2_grpc.SegmentationStub(self.channel)
        self.mapping = mapping_pb2_grpc.MappingStub(self.channel)
        self.health_stub = health_pb2_grpc.HealthStub(self.channel)

    # ------------------------------------------------------------------ plumbing
    def _metadata(self, session_id: Optional[str] = None) -> list[tuple[str, str]]:
        metadata = []
        if self._token:
            metadata.append(("authorization", f"Bearer {self._token}"))
        if session_id:
            metadata.append((SESSION_HEADER, session_id))
        return metadata

    def _kw(self, session_id: Optional[str] = None, timeout_s: Optional[float] = None, *,
            stream: bool = False) -> dict:
        """Call options. `timeout_s` (default: the client's) is a deadline for the whole call, so
        streams get none unless one is given: a mapping stream may run for hours (the server
        ends idle streams itself after stream_read_timeout_s)."""
        default = None if stream else self.timeout_s
        return {"metadata": self._metadata(session_id), "timeout": timeout_s if timeout_s is not None else default}

    def close(self) -> None:
        self.channel.close()

    def __enter__(self) -> "MatmapClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def wait_ready(self, timeout_s: float = 60.0, service: str = "") -> None:
        """Block until grpc.health.v1 reports SERVING (the model is loaded and warmed)."""
        import time
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                if self.health(service) == "SERVING":
                    return
            except grpc.RpcError:
                pass
            if time.monotonic() > deadline:
                raise TimeoutError(f"server not SERVING after {timeout_s} s")
            time.sleep(0.1)

    def health(self, service: str = "") -> str:
        response = self.health_stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=5)
        return health_pb2.HealthCheckResponse.ServingStatus.Name(response.status)

    # ------------------------------------------------------------------ segmentation
    @staticmethod
    def segment_request(image: np.ndarray | types_pb2.Image, *, encoding: int = E.RGB8, with_crf: bool = True,
                        return_probabilities: bool = False, return_confidence: bool = False,
                        working_size: Optional[tuple[int, int]] = None, label_encoding: int = E.LABELS_8UC1,
                        sequence: int = 0, timestamp_ns: int = 0) -> segmentation_pb2.SegmentRequest:
        msg = image if isinstance(image, types_pb2.Image) else frames.color_image(image, encoding)
        options = segmentation_pb2.SegmentOptions(label_encoding=label_encoding, disable_crf=not with_crf,
                                                  return_probabilities=return_probabilities,
                                                  return_confidence=return_confidence)
        if working_size:
            options.working_width, options.working_height = working_size
        return segmentation_pb2.SegmentRequest(image=msg, options=options, sequence=sequence, timestamp_ns=timestamp_ns)

    def segment(self, image: np.ndarray | types_pb2.Image, *, timeout_s: Optional[float] = None,
                **options: Any) -> Segmentation:
        """Labels for an RGB uint8 [H, W, 3] array (or a ready Image message)."""
        response = self.segmentation.Segment(self.segment_request(image, **options), **self._kw(None, timeout_s))
        return _segmentation(response)

    def stream_segment(self, images: Iterable[np.ndarray], *, timeout_s: Optional[float] = None,
                       **options: Any) -> Iterator[Segmentation]:
        """Segment a stream of images; results come back in order."""
        requests = (self.segment_request(image, sequence=i, **options) for i, image in enumerate(images))
        for response in self.segmentation.StreamSegment(requests, **self._kw(None, timeout_s, stream=True)):
            yield _segmentation(response)

    def model_info(self) -> segmentation_pb2.ModelInfo:
        return self.segmentation.GetModelInfo(segmentation_pb2.GetModelInfoRequest(), **self._kw())

    # ------------------------------------------------------------------ mapping
    def create_session(self, intrinsics: Any, *, voxel_size_m: float = 0.02, min_depth_m: float = 0.1,
                       max_depth_m: float = 4.0, pose_source: str = "client", max_voxels: int = 0,
                       name: str = "", session_id: Optional[str] = None, **config: Any) -> str:
        """A new session; returns its id (drawn here, 128 random bits, unless given)."""
        session_id = session_id or secrets.token_hex(16)
        cfg = mapping_pb2.SessionConfig(intrinsics=intrinsics_message(intrinsics), voxel_size_m=voxel_size_m,
                                        min_depth_m=min_depth_m, max_depth_m=max_depth_m,
                                        pose_source=_POSE_SOURCES[pose_source], max_voxels=max_voxels, name=name,
                                        **config)
        info = self.mapping.CreateSession(mapping_pb2.CreateSessionRequest(config=cfg, session_id=session_id),
                                          **self._kw(session_id))
        return info.session_id

    @staticmethod
    def frame_request(session_id: str, rgb: np.ndarray | types_pb2.Image, depth: np.ndarray | types_pb2.Image, *,
                      camera_to_world: Any = None, depth_scale: float = 1000.0, color_encoding: int = E.RGB8,
                      depth_encoding: Optional[int] = None, return_labels: bool = False, sequence: int = 0,
                      timestamp_ns: int = 0, segment_options: Optional[segmentation_pb2.SegmentOptions] = None
                      ) -> mapping_pb2.IntegrateFrameRequest:
        """depth: uint16 raw units (depth_scale per metre) or float32 metres."""
        color_msg = rgb if isinstance(rgb, types_pb2.Image) else frames.color_image(rgb, color_encoding)
        depth_msg = depth if isinstance(depth, types_pb2.Image) else \
            frames.depth_image(np.asarray(depth), depth_encoding, depth_scale)
        request = mapping_pb2.IntegrateFrameRequest(
            session_id=session_id, frame=types_pb2.Frame(color=color_msg, depth=depth_msg, sequence=sequence,
                                                         timestamp_ns=timestamp_ns),
            return_labels=return_labels)
        if camera_to_world is not None:
            request.camera_to_world.CopyFrom(_pose(camera_to_world))
        if segment_options is not None:
            request.segment_options.CopyFrom(segment_options)
        return request

    def next_sequence(self, session_id: str) -> int:
        """A fresh Frame.sequence for the session: microseconds since the epoch, or the last one
        + 1, whichever is larger, so sequences increase per session and a restarted client does
        not reuse its predecessor's numbers."""
        with self._sequence_lock:
            sequence = max(self._sequences.get(session_id, 0) + 1, time.time_ns() // 1000)
            self._sequences[session_id] = sequence
            return sequence

    def integrate_frame(self, session_id: str, rgb: Any, depth: Any, *, timeout_s: Optional[float] = None,
                        sequence: Optional[int] = None, retries: int = 0, **kw: Any) -> mapping_pb2.IntegrateFrameResponse:
        """One frame. sequence None: next_sequence (0: no idempotency). retries: resend the same
        request on UNAVAILABLE / DEADLINE_EXCEEDED (the server fuses it at most once; a resent
        frame that was fused answers with duplicate=true)."""
        if sequence is None:
            sequence = self.next_sequence(session_id)
        request = self.frame_request(session_id, rgb, depth, sequence=sequence, **kw)
        for attempt in range(retries + 1):
            try:
                return self.mapping.IntegrateFrame(request, **self._kw(session_id, timeout_s))
            except grpc.RpcError as exc:
                retryable = exc.code() in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)
                if attempt == retries or not retryable or not sequence:
                    raise
                time.sleep(min(2.0, 0.1 * 2 ** attempt))
        raise AssertionError("unreachable")

    def integrate_frames(self, session_id: str, frames_iter: Iterable[tuple], *, timeout_s: Optional[float] = None,
                         **kw: Any) -> mapping_pb2.IntegrateFramesSummary:
        """Stream (rgb, depth, camera_to_world | None[, sequence]) tuples of one session, in
        order; frames without a sequence get next_sequence(). Resending a broken stream's frames
        with the same sequences fuses only those the server had not processed."""
        def requests():
            for item in frames_iter:
                rgb, depth, pose = item[:3]
                sequence = item[3] if len(item) > 3 else self.next_sequence(session_id)
                yield self.frame_request(session_id, rgb, depth, camera_to_world=pose, sequence=sequence, **kw)
        return self.mapping.IntegrateFrames(requests(), **self._kw(session_id, timeout_s, stream=True))

    def query(self, session_id: str, request: mapping_pb2.QueryRegionRequest) -> mapping_pb2.QueryRegionResponse:
        request.session_id = session_id
        return self.mapping.QueryRegion(request, **self._kw(session_id))

    def query_box(self, session_id: str, min_xyz: Sequence[float], max_xyz: Sequence[float],
                  **kw: Any) -> mapping_pb2.QueryRegionResponse:
        return self.query(session_id, mapping_pb2.QueryRegionRequest(
            box=mapping_pb2.AxisAlignedBox(min=_vec(min_xyz), max=_vec(max_xyz)), **kw))

    def query_oriented_box(self, session_id: str, center: Sequence[float], extent: Sequence[float],
                           rotation: Any, **kw: Any) -> mapping_pb2.QueryRegionResponse:
        box = mapping_pb2.OrientedBox(center=_vec(center), extent=_vec(extent),
                                      rotation=[float(v) for v in np.asarray(rotation, np.float64).reshape(9)])
        return self.query(session_id, mapping_pb2.QueryRegionRequest(oriented_box=box, **kw))

    def query_sphere(self, session_id: str, center: Sequence[float], radius: float,
                     **kw: Any) -> mapping_pb2.QueryRegionResponse:
        return self.query(session_id, mapping_pb2.QueryRegionRequest(
            sphere=mapping_pb2.Sphere(center=_vec(center), radius=radius), **kw))

    def query_point(self, session_id: str, xyz: Sequence[float], **kw: Any) -> mapping_pb2.QueryRegionResponse:
        return self.query(session_id, mapping_pb2.QueryRegionRequest(point=_vec(xyz), **kw))

    def export_map(self, session_id: str, format: str = "points_ply", *, path: Optional[Path] = None,
                   chunk_bytes: int = 0, timeout_s: Optional[float] = None) -> bytes:
        """The exported file's bytes (also written to `path` if given); checks offsets/total.
        A stream: no deadline unless timeout_s is given (a large map over a slow link takes long)."""
        data = bytearray()
        total = None
        for chunk in self.mapping.ExportMap(mapping_pb2.ExportMapRequest(
                session_id=session_id, format=_EXPORT_FORMATS[format], chunk_bytes=chunk_bytes),
                **self._kw(session_id, timeout_s, stream=True)):
            if chunk.offset != len(data):
                raise IOError(f"export chunk at offset {chunk.offset}, expected {len(data)}")
            data += chunk.data
            total = chunk.total_bytes
        if total is not None and total != len(data):
            raise IOError(f"export truncated: {len(data)} of {total} bytes")
        if path is not None:
            Path(path).write_bytes(bytes(data))
        return bytes(data)

    def save_session(self, session_id: str) -> mapping_pb2.SaveSessionResponse:
        return self.mapping.SaveSession(mapping_pb2.SaveSessionRequest(session_id=session_id), **self._kw(session_id))

    def load_session(self, snapshot_id: str, *, session_id: Optional[str] = None) -> str:
        session_id = session_id or secrets.token_hex(16)
        info = self.mapping.LoadSession(mapping_pb2.LoadSessionRequest(snapshot_id=snapshot_id, session_id=session_id),
                                        **self._kw(session_id))
        return info.session_id

    def resume_session(self, session_id: str) -> str:
        """Load the latest snapshot of `session_id` under the same id, on whichever replica the
        `x-matmap-session` hash routes to now (after a pod loss, drain or idle eviction)."""
        info = self.mapping.LoadSession(mapping_pb2.LoadSessionRequest(session_id=session_id),
                                        **self._kw(session_id))
        return info.session_id

    def close_session(self, session_id: str, *, save: bool = False) -> str:
        """Returns the snapshot id when save=True, else ''."""
        return self.mapping.CloseSession(mapping_pb2.CloseSessionRequest(session_id=session_id, save=save),
                                         **self._kw(session_id)).snapshot_id

    def list_sessions(self) -> list[mapping_pb2.SessionInfo]:
        return list(self.mapping.ListSessions(mapping_pb2.ListSessionsRequest(), **self._kw()).sessions)
