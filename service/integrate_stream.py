"""IntegrateStream: a bidirectional per-frame stream, one answer per frame (issue 15).

Why: IntegrateFrames answers once at the end and one bad frame ends it, so a robot learns about
lost tracking or a refused frame only afterwards. Here every frame is answered, in order, as
soon as it is fused: the pose used, the tracking state, integrated or why not (skip_reason), or
its own FrameError (code, stable reason, field violations relative to the frame's
IntegrateFrameRequest, retry_after_s) — and the stream goes on. Nothing of a refused frame
changes the map (the servicer's own checks run before any change).

What still ends the stream with a status: the stream's own problems — its client cancelled or
its deadline passed, no message within stream_read_timeout_s (STREAM_IDLE), more than
max_stream_frames frames, a stream quota. Frames run through the Mapping servicer's own
per-frame path (validation, admission slot, decode, segmentation, the session's
mapper.frame_pipeline.FramePipeline under the session lock); frames of several sessions may
share one stream. Like IntegrateFrames, a few frames are segmented at once while the oldest is
fused; unlike it, each answer leaves as soon as its frame is fused, so a client that waits for
an answer before sending the next frame never stalls.
"""
from __future__ import annotations

import time
from collections import deque
from concurrent import futures
from typing import Iterator

from matmap.service import streams
from matmap.service.errors import DOMAIN_ERRORS, Cancelled, DeadlineExceeded, InvalidArgument, ResourceExhausted, frame_error
from matmap.service.model_ref import model_ref
from matmap.v1 import mapping_pb2

DEFAULT_WORLD_FRAME = "map"
# why a processed frame was not integrated (IntegrateFrameResponse.skip_reason), stable strings
_SKIP = {mapping_pb2.TRACKING_STATE_LOST: "TRACKING_LOST"}


def skip_reason(response: mapping_pb2.IntegrateFrameResponse) -> str:
    if response.integrated or response.duplicate:
        return ""
    if response.tracking in _SKIP:
        return _SKIP[response.tracking]
    if len(response.camera_to_world.matrix) != 16:
        return "NO_POSE"
    return "NOT_KEYFRAME"


def echo(request: mapping_pb2.IntegrateFrameRequest, response: mapping_pb2.IntegrateFrameResponse) -> None:
    """The frame's ids and why it was not integrated, on its answer (every integrate RPC)."""
    response.frame_id = request.frame.frame_id
    response.camera = request.frame.camera
    response.skip_reason = skip_reason(response)


def check_frame_ids(request: mapping_pb2.IntegrateFrameRequest, config: mapping_pb2.SessionConfig,
                    prefix: str = "") -> None:
    """A pose in another frame than the session's world frame, or an unknown camera, is refused
    (the servicer's prepare_frame runs it for every integrate RPC)."""
    world = config.world_frame_id or DEFAULT_WORLD_FRAME
    if request.camera_to_world.frame_id and request.camera_to_world.frame_id.lstrip("/") != world.lstrip("/"):
        raise InvalidArgument(f"{prefix}camera_to_world.frame_id",
                              f"{request.camera_to_world.frame_id!r} is not this session's world frame {world!r}; "
                              "transform the pose into it (or leave frame_id empty)")
    camera = request.frame.camera
    if camera and camera not in {c.name for c in config.cameras}:
        raise InvalidArgument(f"{prefix}frame.camera", f"{camera!r} is not one of this session's cameras "
                              f"({sorted(c.name for c in config.cameras) or 'none besides the default'})")


def _stream_level(exc: BaseException) -> bool:
    """Errors that are about the call, not the frame: they end the stream."""
    return isinstance(exc, (Cancelled, DeadlineExceeded, streams.StreamIdle))


_END = object()


class _Frame:
    """One frame of the stream between admission and its answer."""

    __slots__ = ("index", "request", "prepared", "error", "timings", "t0", "future")

    def __init__(self, index: int, request: mapping_pb2.IntegrateFrameRequest) -> None:
        self.index, self.request = index, request
        self.prepared = self.error = self.future = None
        self.timings: dict[str, float] = {}
        self.t0 = time.perf_counter()

    def ready(self) -> bool:
        return self.future is None or self.future.done()


def run(servicer, request_iterator, context) -> Iterator[mapping_pb2.IntegrateStreamResponse]:
    """The handler body (the servicer registers it under rpc, which maps the ending status).

    Up to stream_frames_in_flight() frames are decoded and segmented at once on helper threads
    (each in its own admission slot) while the oldest is fused and answered here, in order. The
    next request is read on a helper thread too, and the handler waits for whichever comes
    first, a segmented oldest frame or a new request: an answer never waits for the next frame.
    """
    state = servicer.state
    limit = state.settings.max_stream_frames
    window = max(1, state.settings.stream_frames_in_flight())
    model = model_ref(state.engine)
    requests = streams.timed_requests(request_iterator, context, state.settings.stream_read_timeout_s)
    pending: deque[_Frame] = deque()
    # not a `with`: a read blocked in next() must not hold the handler's ending (it ends with the call)
    reader = futures.ThreadPoolExecutor(1, thread_name_prefix="matmap-istream-read")
    with futures.ThreadPoolExecutor(window, thread_name_prefix="matmap-istream") as pool:
        read = reader.submit(next, requests, _END)
        index = 0
        try:
            while read is not None or pending:
                if pending and pending[0].ready():
                    yield _answer(servicer, pending.popleft(), context, model)
                    continue
                waiting = [f for f in (read, pending[0].future if pending else None) if f is not None]
                futures.wait(waiting, return_when=futures.FIRST_COMPLETED)
                if read is not None and read.done():
                    try:
                        message = read.result()
                    except streams.StreamIdle:
                        while pending:  # the frames received before it went quiet are answered
                            yield _answer(servicer, pending.popleft(), context, model)
                        raise
                    if message is _END:
                        read = None
                        continue
                    if index >= limit:
                        while pending:  # the frames within the limit are answered first
                            yield _answer(servicer, pending.popleft(), context, model)
                        raise ResourceExhausted(f"more than {limit} frames in one IntegrateStream call "
                                                "(max_stream_frames, MATMAP_MAX_STREAM_FRAMES); open a new stream")
                    pending.append(_admit(servicer, pool, index, message.frame, context, window > 1))
                    index += 1
                    read = reader.submit(next, requests, _END)
                    while len(pending) > window:  # a sender faster than segmentation waits here
                        yield _answer(servicer, pending.popleft(), context, model)
        finally:
            for frame in pending:  # let running segmentations end before the pool closes
                if frame.future is not None:
                    frame.future.cancel()
            reader.shutdown(wait=False, cancel_futures=True)
    servicer.refresh_gauges()


def _admit(servicer, pool, index: int, request: mapping_pb2.IntegrateFrameRequest, context, stream: bool) -> _Frame:
    """Validate the frame (cheap) and start its segmentation; a refused frame keeps its error."""
    frame = _Frame(index, request)
    try:
        frame.prepared = servicer.prepare_frame(request, context, "")  # validation incl. check_frame_ids
    except DOMAIN_ERRORS as exc:
        frame.error = exc
        return frame
    if frame.prepared.duplicate is None:
        frame.future = pool.submit(servicer.segment_frame, frame.prepared, context, frame.timings, stream)
    return frame


def _answer(servicer, frame: _Frame, context, model) -> mapping_pb2.IntegrateStreamResponse:
    """Fuse the frame (handler thread, session lock) and build its answer."""
    request = frame.request
    answer = mapping_pb2.IntegrateStreamResponse(index=frame.index, sequence=request.frame.sequence,
                                                 timestamp_ns=request.frame.timestamp_ns, model=model)
    try:
        if frame.error is not None:
            raise frame.error
        if frame.prepared.duplicate is not None:
            response = mapping_pb2.IntegrateFrameResponse()
            response.CopyFrom(frame.prepared.duplicate)
        else:
            response = servicer.fuse_frame(frame.prepared, frame.future.result(), context, frame.timings, frame.t0)
        echo(request, response)
        response.model.CopyFrom(model)
    except DOMAIN_ERRORS as exc:
        if _stream_level(exc):
            raise
        problem = streams.gone(context)
        if problem is not None:  # the call itself is over: no answer can reach the client
            raise problem from None
        answer.error.CopyFrom(frame_error(exc))
    else:
        answer.result.CopyFrom(response)
    return answer
