"""gRPC servicer of the matmap.v1 Mapping service: sessions, frames, queries, exports.

Uses `ServiceState` and the `rpc` wrapper of service.rpc (status mapping, metrics, one log line
per call), as service.servicers does. A frame is validated (session, fields, pose) before admission, decoded
and segmented inside an admission slot, and fused under the session's lock after a last
deadline check, so a refused or late request never changes a map.

Cancellation and retries: right before fusing, under the session lock, a frame whose call is
no longer active (client cancelled, deadline passed) is not fused; a frame with a non-zero
`Frame.sequence` that this session already processed is answered with the first answer
(`duplicate`) and not fused again (service.idempotency).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Optional

import numpy as np

from matmap.v1 import mapping_pb2, mapping_pb2_grpc, types_pb2
from matmap.service import auth, budgets, exports, frames, idempotency, streams, validation
from matmap.service import camera_models, integrate_stream, map_bounds  # issue 15: distortion, per-frame stream, bounds
from matmap.service.errors import (DOMAIN_ERRORS, Cancelled, DeadlineExceeded, FailedPrecondition, InvalidArgument,
                            MatmapError, ResourceExhausted, domain_error)
from matmap.mapper.errors import OverBudgetError
from matmap.mapper.frame_pipeline import FrameResult, Tracking
from matmap.mapper.regions import voxel_bound
from matmap.service.inference import SegmentResult
from matmap.service.ordered_window import InOrderWindow
from matmap.service.rpc import ServiceState, check_deadline, rpc, stage_timings, time_remaining
from matmap.service.servicers import SegmentationServicer
from matmap.service.sessions import Session, valid_requested_id

MAX_QUERY_VOXELS = 500_000          # default of Settings.max_query_voxels (QueryRegion return_voxels cap)
MIN_CHUNK_BYTES = 1024


@dataclass
class PreparedFrame:
    """An IntegrateFrameRequest that passed validation (nothing has changed yet)."""

    session: Session
    camera_to_world: Optional[np.ndarray]
    request: mapping_pb2.IntegrateFrameRequest
    prefix: str
    rgb: Optional[np.ndarray] = None      # uint8 [H, W, 3] colour as sent (after decode())
    depth_m: Optional[np.ndarray] = None  # float32 [h, w] metres at the session's intrinsics size
    fingerprint: str = ""                 # of the request when frame.sequence != 0 (idempotency)
    duplicate: Optional[mapping_pb2.IntegrateFrameResponse] = None  # already processed: the first answer
    cost: int = 0                         # memory estimate (service.budgets), held with the admission slot


class MappingServicer(mapping_pb2_grpc.MappingServicer):
    def __init__(self, state: ServiceState, segmentation: SegmentationServicer) -> None:
        self.state = state
        self.segmentation = segmentation

    def _owner(self, context) -> str:
        return auth.identity(context, self.state.settings.tokens)

    def _session(self, session_id: str, context, field: str = "session_id") -> Session:
        validation.session_id(session_id, field)
        header = auth.session_header(context)
        if header is not None and header != session_id:
            raise InvalidArgument(field, f"disagrees with the {auth.SESSION_HEADER} header ({header!r}); "
                                         "the balancer routes on that header")
        return self.state.require_sessions().get_or_load(session_id, self._owner(context),
                                                         quota_key=self.state.client_key(context))

    def _map_slot(self, context, cost: int = 0, what: str = "this call"):
        """A slot of the map-call limiter (max_concurrent_map_requests + max_map_queue) holding the
        call's memory estimate: queries, exports, snapshots, session create/load/close."""
        return self.state.map_limiter.slot(time_remaining(context), cost_bytes=cost, what=what)

    def refresh_gauges(self) -> None:
        sessions = self.state.sessions
        if sessions is not None:
            self.state.metrics.sessions.set(sessions.count())
            self.state.metrics.voxels.set(sessions.total_voxels())

    # --------------------------------------------------------------------------- frames
    def prepare_frame(self, request: mapping_pb2.IntegrateFrameRequest, context, prefix: str) -> PreparedFrame:
        """The cheap checks (session, fields, pose), before admission."""
        session = self._session(request.session_id, context, f"{prefix}session_id")
        if not request.HasField("frame"):
            raise InvalidArgument(f"{prefix}frame", "required")
        integrate_stream.check_frame_ids(request, session.config, prefix)  # pose frame, camera name
        frame = request.frame
        if not frame.HasField("color"):
            raise InvalidArgument(f"{prefix}frame.color", "required (the image to segment)")
        if not frame.HasField("depth"):
            raise InvalidArgument(f"{prefix}frame.depth", "required for mapping")
        validation.segment_options(request.segment_options, f"{prefix}segment_options")
        if request.segment_options.disable_crf and not self.state.engine.has_fcn:
            raise FailedPrecondition(f"{prefix}segment_options.disable_crf: this model has no fcn.onnx")
        camera_to_world = None
        if session.config.pose_source == mapping_pb2.POSE_SOURCE_CLIENT:
            if not request.HasField("camera_to_world"):
                raise InvalidArgument(f"{prefix}camera_to_world", "required: this session's pose_source is CLIENT")
            camera_to_world = validation.pose(request.camera_to_world, f"{prefix}camera_to_world")
            # bounded translation: everything the camera can see must fit the map (OUT_OF_RANGE)
            session.pipeline.check_camera(camera_to_world, f"{prefix}camera_to_world.matrix",
                                          camera_models.frame_intrinsics(session.config, request.frame.camera))
        prepared = PreparedFrame(session, camera_to_world, request, prefix)
        if request.frame.sequence:
            # early answer for a retry of a processed frame (no slot, no inference); fuse_frame re-checks
            # under the session lock, which is what makes it exact
            prepared.fingerprint = idempotency.fingerprint(request)
            prepared.duplicate = session.ledger.lookup(request.frame.sequence, prepared.fingerprint,
                                                       f"{prefix}frame.sequence")
        if prepared.duplicate is None:
            prepared.cost = self._frame_cost(session, request, prefix)
        return prepared

    def _frame_cost(self, session: Session, request: mapping_pb2.IntegrateFrameRequest, prefix: str) -> int:
        """The working-size budget, then the frame's memory estimate (refused over max_request_bytes)."""
        s, config = self.state.settings, session.config
        width, height = self.segmentation.working_size(request.segment_options)
        budgets.check_working_size(width, height, s, f"{prefix}segment_options")
        k = camera_models.frame_camera(config, request.frame.camera)  # the frame's camera (issue 15)
        cost = budgets.frame_bytes(
            s, self.state.engine.num_classes, request.ByteSize(), budgets.image_pixels(request.frame.color, s.max_pixels),
            k.width * k.height, width * height, stride=int(config.pixel_stride or 1),
            max_voxels=int(config.max_voxels), map_bytes=int(session.voxel_map.stats().bytes),
            tsdf=session.tsdf is not None, odometry=session.tracker is not None)
        return budgets.check_request(f"{prefix or 'this '}frame", cost, s,
                                     "send smaller images, raise config.pixel_stride or ask for a smaller working size")

    def _decode(self, prepared: PreparedFrame, timings: dict[str, float]) -> None:
        """Decode and check both images (inside the admission slot; still before any change)."""
        frame, prefix, max_pixels = prepared.request.frame, prepared.prefix, self.state.settings.max_pixels
        with self.state.metrics.time_stage("decode", timings):
            prepared.depth_m = frames.decode_depth(frame.depth, f"{prefix}frame.depth", max_pixels)
            k = camera_models.frame_camera(prepared.session.config, frame.camera)
            if prepared.depth_m.shape != (k.height, k.width):
                raise InvalidArgument(f"{prefix}frame.depth",
                                      f"{prepared.depth_m.shape[1]}x{prepared.depth_m.shape[0]} does not match the "
                                      f"session intrinsics {k.width}x{k.height}")
            prepared.rgb = frames.decode_color(frame.color, f"{prefix}frame.color", max_pixels)
            prepared.rgb, prepared.depth_m = camera_models.rectify(prepared.rgb, prepared.depth_m, k)

    def _segment_frame(self, prepared: PreparedFrame, context, timings: dict[str, float], *, stream: bool = False
                       ) -> SegmentResult:
        """Decode + segment (caller holds an admission slot). stream: on the engine's stream
        sessions (one of several frames segmented at once)."""
        options = prepared.request.segment_options
        self._decode(prepared, timings)
        check_deadline(context, "inference")
        with self.state.metrics.time_stage("inference", timings):
            return self.state.engine.segment(prepared.rgb, working_size=self.segmentation.working_size(options),
                                             with_crf=not options.disable_crf, stream=stream)

    def fuse_frame(self, prepared: PreparedFrame, result: SegmentResult, context,
                   timings: dict[str, float], t0: float) -> mapping_pb2.IntegrateFrameResponse:
        """Integrate one segmented frame under the session lock; the response."""
        request, session = prepared.request, prepared.session
        response = mapping_pb2.IntegrateFrameResponse(session_id=session.session_id,
                                                      timestamp_ns=request.frame.timestamp_ns,
                                                      sequence=request.frame.sequence)
        sequence = request.frame.sequence
        with session.lock:
            session.check_open()  # closed: NOT_FOUND; moved to another replica: UNAVAILABLE (fleet mode)
            duplicate = session.ledger.lookup(sequence, prepared.fingerprint, f"{prepared.prefix}frame.sequence")
            if duplicate is not None:
                return duplicate
            _check_active(context)  # a call that is gone is not fused (its retry will be)
            camera = camera_models.frame_intrinsics(session.config, request.frame.camera)  # None: the default
            with self.state.metrics.time_stage("integration", timings):
                try:  # the session's mapper.frame_pipeline.FramePipeline: track, keyframe, fuse, TSDF
                    frame = session.pipeline.process(prepared.rgb, prepared.depth_m, result.probs,
                                                     prepared.camera_to_world,
                                                     before_change=lambda: check_deadline(context, "integration"),
                                                     intrinsics=camera)
                except OverBudgetError as exc:
                    raise ResourceExhausted(f"{prepared.prefix}{exc}") from None
            if frame.integrated:
                session.touch()
            _frame_response(frame, response)
            integrate_stream.echo(request, response)  # frame_id, camera, skip_reason
            response.stats.CopyFrom(session.stats())
            session.ledger.record(sequence, prepared.fingerprint, response)
            view = self.state.live_view
            if view is not None:  # Settings.live_view: only enqueued here (service.live_view)
                view.frame(session.session_id, frame.frames_received, prepared.rgb, frame.camera_to_world,
                           camera or session.intrinsics, result.labels)
                if frame.integrated and view.map_due(session.session_id):
                    voxels = session.voxel_map.voxel_arrays()  # a copy, taken under the session lock
                    view.voxel_map(session.session_id, voxels.centers, voxels.labels, voxels.confidence,
                                   session.voxel_map.voxel_size_m)
        if request.return_labels:
            response.labels.CopyFrom(frames.encode_labels(result.labels, request.segment_options.label_encoding))
        response.timings.CopyFrom(stage_timings(timings, t0))
        return response

    def segment_frame(self, prepared: PreparedFrame, context, timings: dict[str, float], stream: bool):
        check_deadline(context, "decode")
        with self.state.limiter.slot(time_remaining(context), wait_beyond_queue=True, cost_bytes=prepared.cost,
                                     what=f"{prepared.prefix}frame"):
            return self._segment_frame(prepared, context, timings, stream=stream)


    # --------------------------------------------------------------------------- RPCs
    @rpc("CreateSession")
    def CreateSession(self, request, context):
        sessions = self.state.require_sessions()
        requested = valid_requested_id(request.session_id)
        header = auth.session_header(context)
        if header is not None and requested and header != requested:
            raise InvalidArgument("session_id", f"disagrees with the {auth.SESSION_HEADER} header")
        if not request.HasField("config"):
            raise InvalidArgument("config", "required")
        camera_models.session_distortion(request.config.intrinsics)  # unknown model / coefficients refused
        camera_models.check_cameras(request.config, self.state.settings.max_pixels)
        s = self.state.settings
        config = validation.session_config(request.config, max_pixels=s.max_pixels,
                                           max_voxels_cap=s.default_max_voxels,
                                           num_classes=self.state.engine.num_classes,
                                           default_measurement_confidence=self.state.engine.knowledge.measurement_confidence)
        with self._map_slot(context):
            session = sessions.create(config, self._owner(context), requested,
                                      quota_key=self.state.client_key(context))
        self.refresh_gauges()
        return session.info()

    @rpc("IntegrateFrame")
    def IntegrateFrame(self, request, context):
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        prepared = self.prepare_frame(request, context, "")
        if prepared.duplicate is not None:  # a retry of a processed frame: the first answer again
            return prepared.duplicate
        check_deadline(context, "decode")
        with self.state.limiter.slot(time_remaining(context), cost_bytes=prepared.cost,
                                     what="this frame"):  # one slot: decode, inference, fusion
            result = self._segment_frame(prepared, context, timings)
            response = self.fuse_frame(prepared, result, context, timings, t0)
        self.refresh_gauges()
        return response

    @rpc("IntegrateFrames")
    def IntegrateFrames(self, request_iterator, context):
        """Pipeline, in order: up to `stream_frames_in_flight()` frames are decoded and segmented
        at once (each holding an admission slot, on helper threads, on the engine's stream
        sessions) while the oldest segmented frame is fused into the map (under the session
        lock) on this thread. Frames are read only as far as the window reaches, so flow control
        still pushes back on a fast sender."""
        summary = mapping_pb2.IntegrateFramesSummary()
        limit = self.state.settings.max_stream_frames
        window = self.state.settings.stream_frames_in_flight()

        def finish(item) -> None:
            (index, request, prepared, timings, t0), future = item
            try:
                if future is None:  # a retry of a processed frame (found by prepare_frame)
                    response = prepared.duplicate
                else:
                    response = self.fuse_frame(prepared, future.result(), context, timings, t0)
            except DOMAIN_ERRORS as exc:
                raise self._stream_error(exc, index, request, summary) from None
            summary.frames_received += 1
            if response.duplicate:
                summary.frames_duplicate += 1
            else:
                summary.frames_integrated += int(response.integrated)
            response.ClearField("labels")  # label maps would overflow one message; use IntegrateFrame
            summary.responses.append(response)

        # fuse the oldest while the others segment (a window of 1 still reads one frame ahead)
        with InOrderWindow(max(2, window), threads=window, name="matmap-stream") as pending:
            requests = streams.timed_requests(request_iterator, context, self.state.settings.stream_read_timeout_s)
            try:
                for index, request in enumerate(requests):
                    if index >= limit:
                        raise ResourceExhausted(f"more than {limit} frames in one IntegrateFrames call "
                                                "(max_stream_frames, MATMAP_MAX_STREAM_FRAMES); open a new stream")
                    t0 = time.perf_counter()
                    timings: dict[str, float] = {}
                    try:
                        prepared = self.prepare_frame(request, context, f"requests[{index}].")
                    except DOMAIN_ERRORS as exc:
                        for item in pending.drain():  # the frames before a refused one still count
                            finish(item)
                        raise self._stream_error(exc, index, request, summary) from None
                    tag = (index, request, prepared, timings, t0)
                    if prepared.duplicate is not None:  # a retry of a processed frame: nothing to run
                        pending.submit(tag)
                    else:
                        pending.submit(tag, self.segment_frame, prepared, context, timings, window > 1)
                    if pending.full():
                        finish(pending.pop())
            except streams.StreamIdle as exc:  # the frames received before it went quiet still count
                for item in pending.drain():
                    finish(item)
                exc.message = f"{summary.frames_integrated} earlier frames stay integrated: {exc.message}"
                raise
            for item in pending.drain():
                finish(item)
        self.refresh_gauges()
        return summary

    @staticmethod
    def _stream_error(exc: BaseException, index: int, request, summary) -> MatmapError:
        exc = domain_error(exc)  # a mapper error becomes its service error (one seam)
        exc.message = (f"frame {index} (sequence {request.frame.sequence}) refused, "
                       f"{summary.frames_integrated} earlier frames stay integrated: {exc.message}")
        return exc

    @rpc("QueryRegion")
    def QueryRegion(self, request, context):
        session = self._session(request.session_id, context)
        region = validation.region(request)  # a typed mapper.regions region, validated once
        s = self.state.settings
        # Priced before any work: the voxels the region can hold (at most the map's), the listed ones.
        bound = int(min(len(session.voxel_map), voxel_bound(region, session.config.voxel_size_m)))
        listed = min(bound, s.max_query_voxels) if request.return_voxels else 0
        cost = budgets.check_request("this query", budgets.query_bytes(bound, voxels_returned=listed), s,
                                     "query a smaller region")
        filters = dict(min_observations=int(request.min_observations), min_confidence=float(request.min_confidence))
        with self._map_slot(context, cost, "this query"):
            with session.lock:
                answer = session.voxel_map.query(region, **filters)  # count first: voxels listed only under the cap
                if request.return_voxels and answer.voxel_count > s.max_query_voxels:
                    raise ResourceExhausted(
                        f"return_voxels: the region holds {answer.voxel_count} voxels, over max_query_voxels="
                        f"{s.max_query_voxels} (MATMAP_MAX_QUERY_VOXELS); query a smaller region or use ExportMap")
                if request.return_voxels and answer.voxel_count:
                    answer = session.voxel_map.query(region, **filters, return_voxels=True)
            return region_response(answer, request.return_voxels, s.max_query_voxels)

    @rpc("ExportMap")
    def ExportMap(self, request, context):
        session = self._session(request.session_id, context)
        limit = self.state.settings.max_message_bytes - 4096
        chunk = request.chunk_bytes or (1 << 20)
        if not MIN_CHUNK_BYTES <= chunk <= limit:
            raise InvalidArgument("chunk_bytes", f"must be 0 (1 MiB) or {MIN_CHUNK_BYTES}..{limit}, got {chunk}")
        fmt = request.format or mapping_pb2.EXPORT_FORMAT_POINTS_PLY
        if fmt not in mapping_pb2.ExportFormat.values():
            raise InvalidArgument("format", f"unknown value {request.format}")
        s, name = self.state.settings, mapping_pb2.ExportFormat.Name(fmt)
        voxels = len(session.voxel_map)
        file_bytes, peak = budgets.export_bytes(fmt, voxels, self.state.engine.num_classes,
                                                session.tsdf.blocks if session.tsdf is not None else 0)
        if file_bytes > s.max_export_bytes:
            raise ResourceExhausted(f"format {name}: the file would be ~{file_bytes >> 20} MiB ({voxels} voxels), "
                                    f"over max_export_bytes={s.max_export_bytes >> 20} MiB (MATMAP_MAX_EXPORT_BYTES); "
                                    "query regions instead, or lower config.max_voxels")
        budgets.check_request(f"this {name} export", peak, s, "query regions instead, or lower config.max_voxels")
        with self._map_slot(context, peak, f"this {name} export"):
            data = exports.export_bytes(session, fmt, self.state.engine.palette)  # the lock only to copy
            self.state.memory.hold(len(data))  # the file stays in memory while it streams
        total = len(data)
        try:
            for offset in range(0, max(total, 1), chunk):
                piece = data[offset:offset + chunk]
                yield mapping_pb2.ExportChunk(data=piece, offset=offset, total_bytes=total,
                                              last=offset + chunk >= total)
        finally:
            self.state.memory.release_call(total)

    @rpc("SaveSession")
    def SaveSession(self, request, context):
        session = self._session(request.session_id, context)
        with self._map_slot(context, 2 * int(session.voxel_map.stats().bytes), "this snapshot"):
            snapshot_id, size, sha = self.state.sessions.save(session)
        return mapping_pb2.SaveSessionResponse(snapshot_id=snapshot_id, bytes=size, sha256=sha)

    @rpc("LoadSession")
    def LoadSession(self, request, context):
        sessions = self.state.require_sessions()
        if request.snapshot_id or not request.session_id:
            validation.snapshot_id(request.snapshot_id)
        requested = valid_requested_id(request.session_id)
        with self._map_slot(context):  # the session's own reservation is taken in sessions.load
            session = sessions.load(request.snapshot_id, self._owner(context), requested,
                                    quota_key=self.state.client_key(context))
        self.refresh_gauges()
        return session.info()

    @rpc("CloseSession")
    def CloseSession(self, request, context):
        session = self._session(request.session_id, context)
        cost = 2 * int(session.voxel_map.stats().bytes) if request.save else 0
        with self._map_slot(context, cost, "this snapshot"):  # waits for the session's in-flight frame
            view = self.state.live_view
            if view is not None:  # the final map, then the session's recording ends
                with session.lock:
                    voxels = session.voxel_map.voxel_arrays()
                view.voxel_map(session.session_id, voxels.centers, voxels.labels, voxels.confidence,
                               session.voxel_map.voxel_size_m)
            snapshot = self.state.sessions.close(session.session_id, session.owner, save=request.save)
            if view is not None:
                view.close_session(session.session_id)
        self.refresh_gauges()
        return mapping_pb2.CloseSessionResponse(snapshot_id=snapshot)

    @rpc("GetSession")
    def GetSession(self, request, context):
        session = self._session(request.session_id, context)
        with session.lock:
            info = session.info()
            map_bounds.fill(info.stats, session.voxel_map)
        info.config.world_frame_id = info.config.world_frame_id or integrate_stream.DEFAULT_WORLD_FRAME
        return mapping_pb2.GetSessionResponse(session=info)

    @rpc("IntegrateStream")
    def IntegrateStream(self, request_iterator, context):
        yield from integrate_stream.run(self, request_iterator, context)

    @rpc("ListSessions")
    def ListSessions(self, request, context):
        sessions = self.state.require_sessions()
        return mapping_pb2.ListSessionsResponse(sessions=[s.info() for s in sessions.list(self._owner(context))])


_TRACKING = {Tracking.CLIENT_POSE: mapping_pb2.TRACKING_STATE_CLIENT_POSE, Tracking.OK: mapping_pb2.TRACKING_STATE_OK,
             Tracking.LOST: mapping_pb2.TRACKING_STATE_LOST}


def _frame_response(frame: FrameResult, response: mapping_pb2.IntegrateFrameResponse) -> None:
    """mapper FrameResult -> the IntegrateFrameResponse fields it answers."""
    response.tracking = _TRACKING.get(frame.tracking, mapping_pb2.TRACKING_STATE_UNSPECIFIED)
    if frame.camera_to_world is not None:
        response.camera_to_world.CopyFrom(validation.pose_message(frame.camera_to_world))
    response.integrated = frame.integrated
    response.points_integrated = frame.points
    response.voxels_updated = frame.voxels_updated


def _check_active(context) -> None:
    """Right before fusing (under the session lock): the call must still be wanted. A client
    that cancelled, or whose deadline passed, gets no fusion: it cannot see the answer and
    would retry, which would fuse the frame twice."""
    if context.is_active():
        return
    remaining = time_remaining(context)
    if remaining is not None and remaining <= 0:
        raise DeadlineExceeded("deadline passed before integration; the frame was not fused")
    raise Cancelled("the client cancelled the call before integration; the frame was not fused")


def region_response(answer: Any, with_voxels: bool, max_voxels: int = MAX_QUERY_VOXELS) -> mapping_pb2.QueryRegionResponse:
    """mapper RegionAnswer -> QueryRegionResponse (per_class comes sorted by voxel count, largest first)."""
    response = mapping_pb2.QueryRegionResponse(
        voxel_count=int(answer.voxel_count),
        dominant_class=int(answer.dominant_class) if answer.dominant_class is not None else 0,
        dominant_class_name=answer.dominant_class_name or "",
        dominant_confidence=float(answer.dominant_confidence or 0.0),
        mean_entropy=float(answer.mean_entropy or 0.0), empty=int(answer.voxel_count) == 0)
    for stat in answer.per_class:
        response.classes.add(class_index=int(stat.class_index), class_name=stat.class_name,
                             voxel_count=int(stat.voxel_count), volume_m3=float(stat.volume_m3),
                             mean_posterior=float(stat.mean_posterior))
    if with_voxels and answer.voxels is not None:
        voxels = answer.voxels
        count = len(voxels.labels)
        if count > max_voxels:  # counted before the voxels were built (QueryRegion); kept as a guard
            raise ResourceExhausted(f"return_voxels: {count} voxels exceed max_query_voxels={max_voxels}; use ExportMap")
        centers = np.asarray(voxels.centers, np.float64)
        labels = np.asarray(voxels.labels)
        confidence = np.asarray(voxels.confidence, np.float32)
        observations = np.asarray(voxels.observations)
        for i in range(count):
            response.voxels.add(center=types_pb2.Vector3(x=centers[i, 0], y=centers[i, 1], z=centers[i, 2]),
                                label=int(labels[i]), confidence=float(confidence[i]),
                                observations=int(observations[i]))
    return response
