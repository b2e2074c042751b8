"""The asyncio client (grpc.aio): MatmapClient's API with `await`, `async with` and async
iterators. Same deadlines (the client's per unary call, none on whole streams unless given),
the same retry policy in the channel's service config, the same MatmapError."""
from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any, AsyncIterable, AsyncIterator, Awaitable, Callable, Iterable, Optional, TypeVar, Union

import grpc
import grpc.aio
from grpc_health.v1 import health_pb2, health_pb2_grpc

from matmap.client import _common as c
from matmap.client._common import RetryPolicy, Segmentation, TlsConfig
from matmap.client.errors import MatmapError
from matmap.v1 import mapping_pb2, mapping_pb2_grpc, segmentation_pb2, segmentation_pb2_grpc

T = TypeVar("T")


async def _rpc(name: str, call: Awaitable[T]) -> T:
    try:
        return await call
    except grpc.RpcError as exc:
        raise MatmapError.from_rpc(exc, name) from exc


async def _aiter(items: Union[Iterable[Any], AsyncIterable[Any]]) -> AsyncIterator[Any]:
    if hasattr(items, "__aiter__"):
        async for item in items:  # type: ignore[union-attr]
            yield item
    else:
        for item in items:  # type: ignore[union-attr]
            yield item


class AsyncMatmapClient:
    """One grpc.aio channel; use inside a running event loop, `async with` or `await close()`."""

    def __init__(self, target: str, *, token: Optional[str] = None, tls: TlsConfig | bool | None = None,
                 timeout_s: Optional[float] = c.DEFAULT_TIMEOUT_S,
                 max_message_bytes: int = c.DEFAULT_MAX_MESSAGE_BYTES,
                 retry: Optional[RetryPolicy] = RetryPolicy()) -> None:
        tls_cfg = c.tls_config(tls)
        options = c.channel_options(max_message_bytes, retry, tls_cfg)
        self.channel: grpc.aio.Channel = (
            grpc.aio.secure_channel(target, c.credentials(tls_cfg), options=options) if tls_cfg
            else grpc.aio.insecure_channel(target, options=options))
        self._calls = c.CallOptions(token, timeout_s)
        self._sequences = c.Sequences()
        self.segmentation = segmentation_pb2_grpc.SegmentationStub(self.channel)
        self.mapping = mapping_pb2_grpc.MappingStub(self.channel)
        self.health_stub = health_pb2_grpc.HealthStub(self.channel)

    @property
    def timeout_s(self) -> Optional[float]:
        return self._calls.timeout_s

    async def close(self) -> None:
        await self.channel.close(grace=None)

    async def __aenter__(self) -> "AsyncMatmapClient":
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def health(self, service: str = "", *, timeout_s: float = 5.0) -> str:
        response = await _rpc("Health.Check", self.health_stub.Check(
            health_pb2.HealthCheckRequest(service=service), timeout=timeout_s))
        return health_pb2.HealthCheckResponse.ServingStatus.Name(response.status)

    async def wait_ready(self, timeout_s: float = 60.0, service: str = "") -> None:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while True:
            try:
                if await self.health(service) == "SERVING":
                    return
            except grpc.RpcError:
                pass
            if loop.time() > deadline:
                raise TimeoutError(f"server not SERVING after {timeout_s} s")
            await asyncio.sleep(0.1)

    # ------------------------------------------------------------------ segmentation
    async def segment(self, image: Any, *, timeout_s: Optional[float] = None, **options: Any) -> Segmentation:
        response = await _rpc("Segment", self.segmentation.Segment(
            c.segment_request(image, **options), **self._calls.kw(None, timeout_s)))
        return c.segmentation(response)

    async def stream_segment(self, images: Union[Iterable[Any], AsyncIterable[Any]], *,
                             timeout_s: Optional[float] = None, **options: Any) -> AsyncIterator[Segmentation]:
        async def requests() -> AsyncIterator[segmentation_pb2.SegmentRequest]:
            i = 0
            async for image in _aiter(images):
                yield c.segment_request(image, sequence=i, **options)
                i += 1
        call = self.segmentation.StreamSegment(requests(), **self._calls.kw(None, timeout_s, stream=True))
        try:
            async for response in call:
                yield c.segmentation(response)
        except grpc.RpcError as exc:
            raise MatmapError.from_rpc(exc, "StreamSegment") from exc

    async def model_info(self, *, timeout_s: Optional[float] = None) -> segmentation_pb2.ModelInfo:
        return await _rpc("GetModelInfo", self.segmentation.GetModelInfo(
            segmentation_pb2.GetModelInfoRequest(), **self._calls.kw(None, timeout_s)))

    # ------------------------------------------------------------------ mapping
    async def create_session(self, intrinsics: Any, *, session_id: Optional[str] = None,
                             timeout_s: Optional[float] = None, **config: Any) -> str:
        session_id = session_id or c.new_session_id()
        info = await _rpc("CreateSession", self.mapping.CreateSession(
            c.create_session_request(intrinsics, session_id=session_id, **config),
            **self._calls.kw(session_id, timeout_s)))
        return info.session_id

    def next_sequence(self, session_id: str) -> int:
        return self._sequences.next(session_id)

    async def integrate_frame(self, session_id: str, rgb: Any, depth: Any, *, timeout_s: Optional[float] = None,
                              sequence: Optional[int] = None, **kw: Any) -> mapping_pb2.IntegrateFrameResponse:
        if sequence is None:
            sequence = self.next_sequence(session_id)
        request = c.frame_request(session_id, rgb, depth, sequence=sequence, **kw)
        return await _rpc("IntegrateFrame", self.mapping.IntegrateFrame(
            request, **self._calls.kw(session_id, timeout_s)))

    async def integrate_frames(self, session_id: str, frames_iter: Union[Iterable[tuple], AsyncIterable[tuple]], *,
                               timeout_s: Optional[float] = None, **kw: Any) -> mapping_pb2.IntegrateFramesSummary:
        async def requests() -> AsyncIterator[mapping_pb2.IntegrateFrameRequest]:
            async for item in _aiter(frames_iter):
                rgb, depth, camera_to_world = item[:3]
                sequence = item[3] if len(item) > 3 else self.next_sequence(session_id)
                yield c.frame_request(session_id, rgb, depth, camera_to_world=camera_to_world, sequence=sequence,
                                      **kw)
        return await _rpc("IntegrateFrames", self.mapping.IntegrateFrames(
            requests(), **self._calls.kw(session_id, timeout_s, stream=True)))

    async def integrate_stream(self, session_id: str, frames_iter: Union[Iterable[tuple], AsyncIterable[tuple]], *,
                               timeout_s: Optional[float] = None, **kw: Any) -> AsyncIterator[mapping_pb2.IntegrateStreamResponse]:
        """Per-frame streaming (as MatmapClient.integrate_stream): one answer per frame, in order."""
        async def requests() -> AsyncIterator[mapping_pb2.IntegrateStreamRequest]:
            async for item in _aiter(frames_iter):
                rgb, depth, camera_to_world = item[:3]
                sequence = item[3] if len(item) > 3 else self.next_sequence(session_id)
                yield mapping_pb2.IntegrateStreamRequest(frame=c.frame_request(
                    session_id, rgb, depth, camera_to_world=camera_to_world, sequence=sequence, **kw))
        call = self.mapping.IntegrateStream(requests(), **self._calls.kw(session_id, timeout_s, stream=True))
        try:
            async for answer in call:
                yield answer
        except grpc.RpcError as exc:
            raise MatmapError.from_rpc(exc, "IntegrateStream") from exc

    async def get_session(self, session_id: str, *,
                          timeout_s: Optional[float] = None) -> mapping_pb2.GetSessionResponse:
        """The session's config, statistics and map bounds (session.stats.bounds, unset when empty)."""
        return await _rpc("GetSession", self.mapping.GetSession(mapping_pb2.GetSessionRequest(session_id=session_id),
                                                                **self._calls.kw(session_id, timeout_s)))

    async def query(self, session_id: str, request: mapping_pb2.QueryRegionRequest, *,
                    timeout_s: Optional[float] = None) -> mapping_pb2.QueryRegionResponse:
        request.session_id = session_id
        return await _rpc("QueryRegion", self.mapping.QueryRegion(request, **self._calls.kw(session_id, timeout_s)))

    async def query_box(self, session_id: str, min_xyz: Any, max_xyz: Any,
                        **kw: Any) -> mapping_pb2.QueryRegionResponse:
        timeout_s = kw.pop("timeout_s", None)
        return await self.query(session_id, c.box_request(min_xyz, max_xyz, **kw), timeout_s=timeout_s)

    async def query_oriented_box(self, session_id: str, center: Any, extent: Any, rotation: Any,
                                 **kw: Any) -> mapping_pb2.QueryRegionResponse:
        timeout_s = kw.pop("timeout_s", None)
        return await self.query(session_id, c.oriented_box_request(center, extent, rotation, **kw),
                                timeout_s=timeout_s)

    async def query_sphere(self, session_id: str, center: Any, radius: float,
                           **kw: Any) -> mapping_pb2.QueryRegionResponse:
        timeout_s = kw.pop("timeout_s", None)
        return await self.query(session_id, c.sphere_request(center, radius, **kw), timeout_s=timeout_s)

    async def query_point(self, session_id: str, xyz: Any, **kw: Any) -> mapping_pb2.QueryRegionResponse:
        timeout_s = kw.pop("timeout_s", None)
        return await self.query(session_id, c.point_request(xyz, **kw), timeout_s=timeout_s)

    async def export_map(self, session_id: str, format: str = "points_ply", *, path: Optional[Path] = None,
                         chunk_bytes: int = 0, timeout_s: Optional[float] = None) -> bytes:
        assembler = c.ExportAssembler()
        call = self.mapping.ExportMap(c.export_request(session_id, format, chunk_bytes),
                                      **self._calls.kw(session_id, timeout_s, stream=True))
        try:
            async for chunk in call:
                assembler.add(chunk)
        except grpc.RpcError as exc:
            raise MatmapError.from_rpc(exc, "ExportMap") from exc
        return assembler.finish(path)

    async def save_session(self, session_id: str, *,
                           timeout_s: Optional[float] = None) -> mapping_pb2.SaveSessionResponse:
        return await _rpc("SaveSession", self.mapping.SaveSession(
            mapping_pb2.SaveSessionRequest(session_id=session_id), **self._calls.kw(session_id, timeout_s)))

    async def load_session(self, snapshot_id: str, *, session_id: Optional[str] = None,
                           timeout_s: Optional[float] = None) -> str:
        session_id = session_id or c.new_session_id()
        info = await _rpc("LoadSession", self.mapping.LoadSession(
            mapping_pb2.LoadSessionRequest(snapshot_id=snapshot_id, session_id=session_id),
            **self._calls.kw(session_id, timeout_s)))
        return info.session_id

    async def resume_session(self, session_id: str, *, timeout_s: Optional[float] = None) -> str:
        info = await _rpc("LoadSession", self.mapping.LoadSession(
            mapping_pb2.LoadSessionRequest(session_id=session_id), **self._calls.kw(session_id, timeout_s)))
        return info.session_id

    async def call_resuming(self, session_id: str, method: Callable[..., Awaitable[T]], *args: Any,
                            **kw: Any) -> T:
        """`await method(session_id, ...)`; on NOT_FOUND resume from the latest snapshot, once more."""
        try:
            return await method(session_id, *args, **kw)
        except MatmapError as exc:
            if exc.code() != grpc.StatusCode.NOT_FOUND:
                raise
            await self.resume_session(session_id)
        return await method(session_id, *args, **kw)

    async def close_session(self, session_id: str, *, save: bool = False,
                            timeout_s: Optional[float] = None) -> str:
        response = await _rpc("CloseSession", self.mapping.CloseSession(
            mapping_pb2.CloseSessionRequest(session_id=session_id, save=save), **self._calls.kw(session_id, timeout_s)))
        return response.snapshot_id

    async def list_sessions(self, *, timeout_s: Optional[float] = None) -> list[mapping_pb2.SessionInfo]:
        response = await _rpc("ListSessions", self.mapping.ListSessions(
            mapping_pb2.ListSessionsRequest(), **self._calls.kw(None, timeout_s)))
        return list(response.sessions)
