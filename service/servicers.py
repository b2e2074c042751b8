"""gRPC servicer of matmap.v1 Segmentation, and what all servicers share (state, `_rpc`).

The Mapping servicer is in service.mapping_servicer. Every handler is wrapped by `_rpc`, the
ONE place where domain errors (service.errors) become gRPC statuses, where requests, failures
and latency are counted and where one structured log line per call is written. Handlers
validate the request before any work and take an admission slot (service.limiter) before
decoding and inference.
"""
from __future__ import annotations

import functools
import inspect
import json
import logging
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Callable, Optional

import grpc
import numpy as np
import onnxruntime

from matmap.v1 import segmentation_pb2, segmentation_pb2_grpc
from matmap.service import admission, budgets, frames, streams, validation
from matmap.service.auth import SESSION_HEADER
from matmap.service.config import Settings
from matmap.service import model_ref
from matmap.service.errors import abort as abort_with_details
from matmap.service.errors import (Cancelled, DeadlineExceeded, FailedPrecondition, InvalidArgument, MatmapError,
                            domain_error,
                            Unavailable, status_of)
from matmap.service.inference import SegmenterEngine, SegmentResult
from matmap.service.limiter import Limiter
from matmap.service.ordered_window import InOrderWindow
from matmap.service.metrics import Metrics
from matmap.service.sessions import SessionManager

log = logging.getLogger(__name__)
SERVER_VERSION = "0.1.0"


@dataclass
class ServiceState:
    """What the servicers share; `engine`/`sessions` are set once the model is loaded."""

    settings: Settings
    metrics: Metrics
    limiter: Limiter
    engine: Optional[SegmenterEngine] = None
    sessions: Optional[SessionManager] = None
    load_error: str = ""
    ready: threading.Event = field(default_factory=threading.Event)
    draining: bool = False
    map_limiter: Optional[Limiter] = None           # map calls: query, export, save, load, create, close
    quotas: Optional[admission.Quotas] = None       # per-client calls and streams, open streams
    memory: Optional[budgets.MemoryLedger] = None   # set once the model is loaded (capacity after it)

    def client_key(self, context) -> str:
        return admission.client_key(context, self.settings.tokens)

    def require_engine(self) -> SegmenterEngine:
        if self.engine is None or not self.ready.is_set():
            raise Unavailable("model not loaded yet" + (f": {self.load_error}" if self.load_error else ""))
        return self.engine

    def require_sessions(self) -> SessionManager:
        self.require_engine()
        assert self.sessions is not None
        return self.sessions


def _time_remaining(context: grpc.ServicerContext) -> float | None:
    remaining = context.time_remaining()
    return None if remaining is None or remaining > 1e7 else remaining


def _check_deadline(context: grpc.ServicerContext, stage: str) -> None:
    remaining = _time_remaining(context)
    if remaining is not None and remaining <= 0:
        raise DeadlineExceeded(f"deadline passed before {stage}")


def _rpc(name: str) -> Callable:
    """Wrap a handler (plain or generator): status mapping, metrics, one log line."""

    def decorate(method: Callable) -> Callable:
        def finish(self, context, t0: float, exc: BaseException | None, *, abort: bool = True,
                   stream: bool = False, session: str = "") -> None:
            # A client that cancelled or whose deadline passed is logged as CANCELLED /
            # DEADLINE_EXCEEDED (what it saw), whatever the handler made of the broken call.
            if exc is None or not isinstance(exc, MatmapError):
                exc = streams.gone(context) or exc
            code, message = (grpc.StatusCode.OK, "") if exc is None else status_of(exc)
            if exc is not None:
                if domain_error(exc) is None:  # a bug (mapper typed errors are the client's)
                    log.error("unhandled error", exc_info=exc, extra={"fields": {"rpc": name}})
                self.state.metrics.failures.labels(name, code.name).inc()
            elapsed = time.perf_counter() - t0
            metrics = self.state.metrics
            (metrics.stream_latency if stream else metrics.latency).labels(name).observe(elapsed)
            fields = {"rpc": name, "code": code.name, "ms": round(elapsed * 1e3, 2), "peer": context.peer()}
            session = session or _session_header(context)
            if session:
                fields["session"] = session
            if exc is not None:
                fields["error"] = message
            log.log(logging.INFO if exc is None else logging.WARNING, "rpc", extra={"fields": fields})
            if exc is not None and abort:
                abort_with_details(context, exc)  # google.rpc.Status details (service.errors)

        def quota(self, context):
            """The per-client call (and stream) quota, held for the whole call (service.admission)."""
            quotas = self.state.quotas
            return quotas.call(name, self.state.client_key(context)) if quotas is not None else _no_quota()

        if inspect.isgeneratorfunction(method):
            @functools.wraps(method)
            def stream_wrapper(self, request, context):
                t0 = time.perf_counter()
                self.state.metrics.requests.labels(name).inc()
                try:
                    with quota(self, context):
                        for message in method(self, request, context):
                            model_ref.stamp(message, self.state.engine)  # the model id in every response
                            yield message
                except GeneratorExit:  # grpc stopped reading: the client went away mid-stream
                    finish(self, context, t0, streams.gone(context) or Cancelled("the client stopped reading"),
                           abort=False, stream=True)
                    raise
                except Exception as exc:  # noqa: BLE001 - mapped to a status in finish()
                    finish(self, context, t0, exc, stream=True)
                    return
                finish(self, context, t0, None, stream=True)
            return stream_wrapper

        @functools.wraps(method)
        def wrapper(self, request, context):
            t0 = time.perf_counter()
            self.state.metrics.requests.labels(name).inc()
            # a message is a unary request; an iterator of them a client stream (IntegrateFrames)
            stream = not hasattr(request, "DESCRIPTOR")
            session = "" if stream else str(getattr(request, "session_id", "") or "")
            try:
                with quota(self, context):
                    response = method(self, request, context)
            except Exception as exc:  # noqa: BLE001 - mapped to a status in finish()
                finish(self, context, t0, exc, stream=stream, session=session)
                return None
            finish(self, context, t0, None, stream=stream, session=session)
            model_ref.stamp(response, self.state.engine)  # the model id in every response (issue 15)
            return response
        return wrapper
    return decorate


@contextmanager
def _no_quota():
    yield


def _session_header(context: grpc.ServicerContext) -> str:
    """The session id the client library sends on every Mapping call (streams included)."""
    for key, value in context.invocation_metadata() or ():
        if key == SESSION_HEADER:
            return str(value)[:64]
    return ""


def _timings(values: dict[str, float], t0: float) -> segmentation_pb2.StageTimings:
    return segmentation_pb2.StageTimings(decode_ms=values.get("decode_ms", 0.0),
                                         inference_ms=values.get("inference_ms", 0.0),
                                         integration_ms=values.get("integration_ms", 0.0),
                                         total_ms=(time.perf_counter() - t0) * 1e3)


class SegmentationServicer(segmentation_pb2_grpc.SegmentationServicer):
    def __init__(self, state: ServiceState) -> None:
        self.state = state

    # --------------------------------------------------------------------------- helpers
    def working_size(self, options: segmentation_pb2.SegmentOptions) -> tuple[int, int]:
        s = self.state.settings
        return (options.working_width or s.working_width, options.working_height or s.working_height)

    def segment_cost(self, image, options: segmentation_pb2.SegmentOptions, field_prefix: str,
                     message_bytes: int, *, probabilities: bool = False, options_field: str = "options") -> int:
        """The working-size budget, then the call's memory estimate (refused over max_request_bytes)."""
        width, height = self.working_size(options)
        budgets.check_working_size(width, height, self.state.settings, f"{field_prefix}{options_field}")
        cost = budgets.segment_bytes(self.state.settings, self.state.engine.num_classes, message_bytes,
                                     budgets.image_pixels(image, self.state.settings.max_pixels), width * height, probabilities=probabilities)
        return budgets.check_request(f"{field_prefix or 'this '}segmentation", cost, self.state.settings,
                                     "send a smaller image or ask for a smaller working size")

    def _segment(self, request: segmentation_pb2.SegmentRequest, context, *, field_prefix: str = "",
                 wait_beyond_queue: bool = False, stream: bool = False) -> segmentation_pb2.SegmentResponse:
        engine = self.state.require_engine()
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        validation.segment_options(request.options, f"{field_prefix}options")
        if request.options.disable_crf and not engine.has_fcn:
            raise FailedPrecondition(f"{field_prefix}options.disable_crf: this model directory has no fcn.onnx")
        if not request.HasField("image"):
            raise InvalidArgument(f"{field_prefix}image", "required")
        cost = self.segment_cost(request.image, request.options, field_prefix, request.ByteSize(),
                                 probabilities=request.options.return_probabilities)
        _check_deadline(context, "decode")
        # Admission before decoding: a refused call costs no decode CPU.
        with self.state.limiter.slot(_time_remaining(context), wait_beyond_queue=wait_beyond_queue,
                                     cost_bytes=cost, what=f"{field_prefix or 'this '}segmentation"):
            with self.state.metrics.time_stage("decode", timings):
                rgb = frames.decode_color(request.image, f"{field_prefix}image", self.state.settings.max_pixels)
            with self.state.metrics.time_stage("inference", timings):
                result = engine.segment(rgb, working_size=self.working_size(request.options),
                                        with_crf=not request.options.disable_crf, stream=stream,
                                        probs=needs_probabilities(request.options))
        with self.state.metrics.time_stage("encode", timings):
            response = segment_response(result, request.options, engine.num_classes)
        response.timestamp_ns = request.timestamp_ns
        response.sequence = request.sequence
        response.timings.CopyFrom(_timings(timings, t0))
        return response

    # --------------------------------------------------------------------------- RPCs
    @_rpc("Segment")
    def Segment(self, request, context):
        return self._segment(request, context)

    @_rpc("StreamSegment")
    def StreamSegment(self, request_iterator, context):
        # In order, with a window of stream_frames_in_flight() requests in flight (each holding
        # its own admission slot, each on the engine's stream sessions): the next request is read
        # only when fewer are pending, so HTTP/2 flow control pushes back on a fast sender.
        window = self.state.settings.stream_frames_in_flight()

        def result(item):
            (index, request), future = item
            try:
                return future.result()
            except MatmapError as exc:
                exc.message = f"message {index} (sequence {request.sequence}): {exc.message}"
                raise

        with InOrderWindow(window, threads=window, name="matmap-segstream") as pending:
            requests = streams.timed_requests(request_iterator, context, self.state.settings.stream_read_timeout_s)
            for index, request in enumerate(requests):
                pending.submit((index, request), self._segment, request, context, field_prefix=f"requests[{index}].",
                               wait_beyond_queue=True, stream=window > 1)
                if pending.full():
                    yield result(pending.pop())
            for item in pending.drain():
                yield result(item)

    @_rpc("GetModelInfo")
    def GetModelInfo(self, request, context):
        engine = self.state.require_engine()
        s = self.state.settings
        return segmentation_pb2.ModelInfo(
            classes=engine.classes,
            palette=[segmentation_pb2.Color(r=r, g=g, b=b) for r, g, b in engine.palette],
            arch=engine.arch, crf_iterations=engine.crf_iterations,
            working_width=s.working_width, working_height=s.working_height, max_pixels=s.max_pixels,
            training=engine.training, server_version=SERVER_VERSION,
            onnxruntime_version=onnxruntime.__version__, model_sha256=engine.model_sha256,
            execution_providers=engine.providers, class_info=[
                segmentation_pb2.ClassInfo(name=c.name, trained=c.trained, has_validation=c.validation_accuracy is not None,
                                           validation_accuracy=c.validation_accuracy or 0.0,
                                           validation_samples=c.validation_samples, validation_data=c.validation_data)
                for c in engine.knowledge.classes],
            temperature=engine.knowledge.temperature,
            default_measurement_confidence=engine.knowledge.measurement_confidence,
            validation_json=json.dumps(engine.knowledge.validation))


def needs_probabilities(options: segmentation_pb2.SegmentOptions) -> bool:
    """Whether a Segment call must fetch the model's probabilities (labels alone otherwise)."""
    return bool(options.return_probabilities or options.return_confidence)


def segment_response(result: SegmentResult, options: segmentation_pb2.SegmentOptions,
                     num_classes: int) -> segmentation_pb2.SegmentResponse:
    response = segmentation_pb2.SegmentResponse(
        labels=frames.encode_labels(result.labels, options.label_encoding), num_classes=num_classes,
        class_fractions=result.class_fractions(num_classes).tolist())
    if options.return_probabilities:
        probs = np.ascontiguousarray(result.probs, "<f4")
        response.probabilities = probs.tobytes()
        response.probabilities_height, response.probabilities_width = probs.shape[1:]
    if options.return_confidence:
        response.confidence.CopyFrom(frames.encode_mono8(result.confidence()))
    return response
