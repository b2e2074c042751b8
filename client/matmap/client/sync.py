"""The blocking client of the matmap v1 API (numpy in, numpy/proto out).

    with MatmapClient("localhost:50051", token="...") as client:
        labels = client.segment(rgb).labels                      # uint8 [H, W]
        sid = client.create_session(intrinsics, voxel_size_m=0.02)
        client.integrate_frame(sid, rgb, depth_mm, camera_to_world=pose)
        answer = client.query_box(sid, [0, 0, 0], [1, 1, 1])

Every mapping call carries `x-matmap-session: <session id>` so a consistent-hash balancer keeps
one session on one replica; the client draws the 128-bit session id itself so even
CreateSession reaches the replica that will own it. A bearer token goes in `authorization`.
Unary calls get the client's deadline (`timeout_s`, per call overridable); whole streams get
none unless one is given. UNAVAILABLE is retried by gRPC itself (RetryPolicy, in the channel's
service config). Every failure is a MatmapError (code(), details()).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Optional, TypeVar

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

from matmap.client import _common as c
from matmap.client._common import RetryPolicy, Segmentation, TlsConfig
from matmap.client.errors import MatmapError
from matmap.v1 import mapping_pb2, mapping_pb2_grpc, segmentation_pb2, segmentation_pb2_grpc, types_pb2

T = TypeVar("T")
E = types_pb2.Encoding


def _rpc(name: str, fn: Callable[..., T], *args: Any, **kw: Any) -> T:
    try:
        return fn(*args, **kw)
    except MatmapError:
        raise
    except grpc.RpcError as exc:
        raise MatmapError.from_rpc(exc, name) from exc


class MatmapClient:
    """One channel to a matmap server. Thread-safe (gRPC channels are); close() or `with`."""

    def __init__(self, target: str, *, token: Optional[str] = None, tls: TlsConfig | bool | None = None,
                 timeout_s: Optional[float] = c.DEFAULT_TIMEOUT_S,
                 max_message_bytes: int = c.DEFAULT_MAX_MESSAGE_BYTES,
                 retry: Optional[RetryPolicy] = RetryPolicy()) -> None:
        tls_cfg = c.tls_config(tls)
        options = c.channel_options(max_message_bytes, retry, tls_cfg)
        self.channel: grpc.Channel = (grpc.secure_channel(target, c.credentials(tls_cfg), options=options)
                                      if tls_cfg else grpc.insecure_channel(target, options=options))
        self._calls = c.CallOptions(token, timeout_s)
        self._sequences = c.Sequences()
        self.segmentation = segmentation_pb2_grpc.SegmentationStub(self.channel)
        self.mapping = mapping_pb2_grpc.MappingStub(self.channel)
        self.health_stub = health_pb2_grpc.HealthStub(self.channel)

    @property
    def timeout_s(self) -> Optional[float]:
        """The default deadline of unary calls (None: no deadline)."""
        return self._calls.timeout_s

    # ------------------------------------------------------------------ plumbing
    def close(self) -> None:
        self.channel.close()

    def __enter__(self) -> "MatmapClient":
        return self

    def __exit__(self, *exc: object) -> None:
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

    def health(self, service: str = "", *, timeout_s: float = 5.0) -> str:
        """grpc.health.v1 status name: SERVING, NOT_SERVING, SERVICE_UNKNOWN."""
        response = _rpc("Health.Check", self.health_stub.Check, health_pb2.HealthCheckRequest(service=service),
                        timeout=timeout_s)
        return health_pb2.HealthCheckResponse.ServingStatus.Name(response.status)

    # ------------------------------------------------------------------ segmentation
    segment_request = staticmethod(c.segment_request)
    frame_request = staticmethod(c.frame_request)

    def segment(self, image: Any, *, timeout_s: Optional[float] = None, **options: Any) -> Segmentation:
        """Labels for an RGB uint8 [H, W, 3] array (or a ready Image message)."""
        response = _rpc("Segment", self.segmentation.Segment, c.segment_request(image, **options),
                        **self._calls.kw(None, timeout_s))
        return c.segmentation(response)

    def stream_segment(self, images: Iterable[Any], *, timeout_s: Optional[float] = None,
                       **options: Any) -> Iterator[Segmentation]:
        """Segment a stream of images; results come back in order. No deadline unless given."""
        requests = (c.segment_request(image, sequence=i, **options) for i, image in enumerate(images))
        responses = _rpc("StreamSegment", self.segmentation.StreamSegment, requests,
                         **self._calls.kw(None, timeout_s, stream=True))
        try:
            for response in responses:
                yield c.segmentation(response)
        except grpc.RpcError as exc:
            raise MatmapError.from_rpc(exc, "StreamSegment") from exc

    def model_info(self, *, timeout_s: Optional[float] = None) -> segmentation_pb2.ModelInfo:
        return _rpc("GetModelInfo", self.segmentation.GetModelInfo, segmentation_pb2.GetModelInfoRequest(),
                    **self._calls.kw(None, timeout_s))

    # ------------------------------------------------------------------ mapping
    def create_session(self, intrinsics: Any, *, session_id: Optional[str] = None,
                       timeout_s: Optional[float] = None, **config: Any) -> str:
        """A new session; returns its id (drawn here, 128 random bits, unless given).
        config: voxel_size_m, min_depth_m, max_depth_m, pose_source ('client' | 'odometry'),
        max_voxels, name and any other SessionConfig field."""
        session_id = session_id or c.new_session_id()
        info = _rpc("CreateSession", self.mapping.CreateSession,
                    c.create_session_request(intrinsics, session_id=session_id, **config),
                    **self._calls.kw(session_id, timeout_s))
        return info.session_id

    def next_sequence(self, session_id: str) -> int:
        """A fresh Frame.sequence for the session (increasing, also across client restarts)."""
        return self._sequences.next(session_id)

    def integrate_frame(self, session_id: str, rgb: Any, depth: Any, *, timeout_s: Optional[float] = None,
                        sequence: Optional[int] = None, retries: int = 0,
                        **kw: Any) -> mapping_pb2.IntegrateFrameResponse:
        """One frame. sequence None: next_sequence (0: no idempotency). retries: also resend
        on DEADLINE_EXCEEDED (UNAVAILABLE is resent by the retry policy); the server fuses a
        sequence at most once, a resent frame it had fused answers duplicate=true."""
        import time
        if sequence is None:
            sequence = self.next_sequence(session_id)
        request = c.frame_request(session_id, rgb, depth, sequence=sequence, **kw)
        for attempt in range(retries + 1):
            try:
                return _rpc("IntegrateFrame", self.mapping.IntegrateFrame, request,
                            **self._calls.kw(session_id, timeout_s))
            except MatmapError as exc:
                retryable = exc.code() in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)
                if attempt == retries or not retryable or not sequence:
                    raise
                time.sleep(min(2.0, 0.1 * 2 ** attempt))
        raise AssertionError("unreachable")

    def integrate_frames(self, session_id: str, frames_iter: Iterable[tuple], *, timeout_s: Optional[float] = None,
                         **kw: Any) -> mapping_pb2.IntegrateFramesSummary:
        """Stream (rgb, depth, camera_to_world | None[, sequence]) tuples of one session, in
        order; frames without a sequence get next_sequence(). Resending a broken stream's frames
        with the same sequences fuses only those the server had not processed. No deadline
        unless given."""
        def requests() -> Iterator[mapping_pb2.IntegrateFrameRequest]:
            for item in frames_iter:
                rgb, depth, camera_to_world = item[:3]
                sequence = item[3] if len(item) > 3 else self.next_sequence(session_id)
                yield c.frame_request(session_id, rgb, depth, camera_to_world=camera_to_world, sequence=sequence,
                                      **kw)
        return _rpc("IntegrateFrames", self.mapping.IntegrateFrames, requests(),
                    **self._calls.kw(session_id, timeout_s, stream=True))

    def integrate_stream(self, session_id: str, frames_iter: Iterable[tuple], *, timeout_s: Optional[float] = None,
                         **kw: Any) -> Iterator[mapping_pb2.IntegrateStreamResponse]:
        """Per-frame streaming (IntegrateStream): yields one answer per frame, in order, as soon as
        the server fused it: `answer.result` (pose used, tracking, integrated / skip_reason) or
        `answer.error` (a FrameError: code, reason, field_violations) for a refused frame; the
        stream goes on after a refused frame. frames_iter as for integrate_frames; kw as for
        integrate_frame (frame_id=, world_frame_id=, return_labels=, ...). No deadline unless given."""
        def requests() -> Iterator[mapping_pb2.IntegrateStreamRequest]:
            for item in frames_iter:
                rgb, depth, camera_to_world = item[:3]
                sequence = item[3] if len(item) > 3 else self.next_sequence(session_id)
                yield mapping_pb2.IntegrateStreamRequest(frame=c.frame_request(
                    session_id, rgb, depth, camera_to_world=camera_to_world, sequence=sequence, **kw))
        answers = self.mapping.IntegrateStream(requests(), **self._calls.kw(session_id, timeout_s, stream=True))
        try:
            yield from answers
        except grpc.RpcError as exc:
            raise MatmapError.from_rpc(exc, "IntegrateStream") from exc

    def get_session(self, session_id: str, *, timeout_s: Optional[float] = None) -> mapping_pb2.GetSessionResponse:
        """The session's config, statistics and map bounds (session.stats.bounds, unset when empty)."""
        return _rpc("GetSession", self.mapping.GetSession, mapping_pb2.GetSessionRequest(session_id=session_id),
                    **self._calls.kw(session_id, timeout_s))

    def map_bounds(self, session_id: str, **kw: Any):
        """((xmin, ymin, zmin), (xmax, ymax, zmax)) in metres of every voxel, or None for an empty map."""
        stats = self.get_session(session_id, **kw).session.stats
        if not stats.HasField("bounds"):
            return None
        b = stats.bounds
        return (b.min.x, b.min.y, b.min.z), (b.max.x, b.max.y, b.max.z)

    def query(self, session_id: str, request: mapping_pb2.QueryRegionRequest, *,
              timeout_s: Optional[float] = None) -> mapping_pb2.QueryRegionResponse:
        request.session_id = session_id
        return _rpc("QueryRegion", self.mapping.QueryRegion, request, **self._calls.kw(session_id, timeout_s))

    def query_box(self, session_id: str, min_xyz: Any, max_xyz: Any, **kw: Any) -> mapping_pb2.QueryRegionResponse:
        timeout_s = kw.pop("timeout_s", None)
        return self.query(session_id, c.box_request(min_xyz, max_xyz, **kw), timeout_s=timeout_s)

    def query_oriented_box(self, session_id: str, center: Any, extent: Any, rotation: Any,
                           **kw: Any) -> mapping_pb2.QueryRegionResponse:
        timeout_s = kw.pop("timeout_s", None)
        return self.query(session_id, c.oriented_box_request(center, extent, rotation, **kw), timeout_s=timeout_s)

    def query_sphere(self, session_id: str, center: Any, radius: float, **kw: Any) -> mapping_pb2.QueryRegionResponse:
        timeout_s = kw.pop("timeout_s", None)
        return self.query(session_id, c.sphere_request(center, radius, **kw), timeout_s=timeout_s)

    def query_point(self, session_id: str, xyz: Any, **kw: Any) -> mapping_pb2.QueryRegionResponse:
        timeout_s = kw.pop("timeout_s", None)
        return self.query(session_id, c.point_request(xyz, **kw), timeout_s=timeout_s)

    def export_map(self, session_id: str, format: str = "points_ply", *, path: Optional[Path] = None,
                   chunk_bytes: int = 0, timeout_s: Optional[float] = None) -> bytes:
        """The exported file's bytes (also written to `path` if given); checks offsets/total.
        A stream: no deadline unless timeout_s is given (a large map over a slow link takes long)."""
        assembler = c.ExportAssembler()
        chunks = _rpc("ExportMap", self.mapping.ExportMap, c.export_request(session_id, format, chunk_bytes),
                      **self._calls.kw(session_id, timeout_s, stream=True))
        try:
            for chunk in chunks:
                assembler.add(chunk)
        except grpc.RpcError as exc:
            raise MatmapError.from_rpc(exc, "ExportMap") from exc
        return assembler.finish(path)

    def save_session(self, session_id: str, *, timeout_s: Optional[float] = None) -> mapping_pb2.SaveSessionResponse:
        return _rpc("SaveSession", self.mapping.SaveSession, mapping_pb2.SaveSessionRequest(session_id=session_id),
                    **self._calls.kw(session_id, timeout_s))

    def load_session(self, snapshot_id: str, *, session_id: Optional[str] = None,
                     timeout_s: Optional[float] = None) -> str:
        session_id = session_id or c.new_session_id()
        info = _rpc("LoadSession", self.mapping.LoadSession,
                    mapping_pb2.LoadSessionRequest(snapshot_id=snapshot_id, session_id=session_id),
                    **self._calls.kw(session_id, timeout_s))
        return info.session_id

    def resume_session(self, session_id: str, *, timeout_s: Optional[float] = None) -> str:
        """Load the latest snapshot of `session_id` under the same id, on whichever replica the
        `x-matmap-session` hash routes to now (after a pod loss, drain or idle eviction)."""
        info = _rpc("LoadSession", self.mapping.LoadSession, mapping_pb2.LoadSessionRequest(session_id=session_id),
                    **self._calls.kw(session_id, timeout_s))
        return info.session_id

    def call_resuming(self, session_id: str, method: Callable[..., T], *args: Any, **kw: Any) -> T:
        """`method(session_id, *args, **kw)`; when the server no longer has the session
        (NOT_FOUND: evicted idle, or its replica went away), resume it from its latest
        snapshot and call once more. A frame is then fused at most once (its sequence)."""
        try:
            return method(session_id, *args, **kw)
        except MatmapError as exc:
            if exc.code() != grpc.StatusCode.NOT_FOUND:
                raise
            self.resume_session(session_id)
        return method(session_id, *args, **kw)

    def close_session(self, session_id: str, *, save: bool = False, timeout_s: Optional[float] = None) -> str:
        """Returns the snapshot id when save=True, else ''."""
        return _rpc("CloseSession", self.mapping.CloseSession,
                    mapping_pb2.CloseSessionRequest(session_id=session_id, save=save),
                    **self._calls.kw(session_id, timeout_s)).snapshot_id

    def list_sessions(self, *, timeout_s: Optional[float] = None) -> list[mapping_pb2.SessionInfo]:
        return list(_rpc("ListSessions", self.mapping.ListSessions, mapping_pb2.ListSessionsRequest(),
                         **self._calls.kw(None, timeout_s)).sessions)
