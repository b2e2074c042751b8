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
mapper.frame_pipeline.FramePipeline under the session lock), one at a time; frames of several
sessions may share one stream. One at a time on purpose: each answer leaves as soon as its frame
is fused, so a client that waits for an answer before sending the next frame never stalls
(IntegrateFrames overlaps the segmentation of later frames instead, for throughput).
"""
from __future__ import annotations

import time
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
    (the servicer's _prepare runs it for every integrate RPC)."""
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


def run(servicer, request_iterator, context) -> Iterator[mapping_pb2.IntegrateStreamResponse]:
    """The handler body (the servicer registers it under _rpc, which maps the ending status)."""
    state = servicer.state
    limit = state.settings.max_stream_frames
    model = model_ref(state.engine)
    requests = streams.timed_requests(request_iterator, context, state.settings.stream_read_timeout_s)
    for index, message in enumerate(requests):
        if index >= limit:
            raise ResourceExhausted(f"more than {limit} frames in one IntegrateStream call "
                                    "(max_stream_frames, MATMAP_MAX_STREAM_FRAMES); open a new stream")
        request = message.frame
        answer = mapping_pb2.IntegrateStreamResponse(index=index, sequence=request.frame.sequence,
                                                     timestamp_ns=request.frame.timestamp_ns, model=model)
        try:
            response = _one(servicer, request, context)
        except DOMAIN_ERRORS as exc:
            if _stream_level(exc):
                raise
            problem = streams.gone(context)
            if problem is not None:  # the call itself is over: no answer can reach the client
                raise problem from None
            answer.error.CopyFrom(frame_error(exc))
        else:
            answer.result.CopyFrom(response)
        yield answer
    servicer._refresh_gauges()


def _one(servicer, request: mapping_pb2.IntegrateFrameRequest, context) -> mapping_pb2.IntegrateFrameResponse:
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    prepared = servicer._prepare(request, context, "")  # validation incl. check_frame_ids
    if prepared.duplicate is not None:
        response = mapping_pb2.IntegrateFrameResponse()
        response.CopyFrom(prepared.duplicate)
    else:
        result = servicer._segment_in_slot(prepared, context, timings, False)
        response = servicer._fuse(prepared, result, context, timings, t0)
    echo(request, response)
    response.model.CopyFrom(model_ref(servicer.state.engine))
    return response
