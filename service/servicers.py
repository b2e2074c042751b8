"""gRPC servicer of matmap.v1 Segmentation (proto <-> SegmenterEngine).

What the servicers share (ServiceState, the `rpc` wrapper: status mapping, metrics, one log
line per call) is in service.rpc; the Mapping servicer is in service.mapping_servicer. Handlers
validate the request before any work and take an admission slot (service.limiter) before
decoding and inference.
"""
from __future__ import annotations

import json
import logging
import time

import numpy as np
import onnxruntime

from matmap.v1 import segmentation_pb2, segmentation_pb2_grpc
from matmap.service import budgets, frames, streams, validation
from matmap.service.errors import FailedPrecondition, InvalidArgument, MatmapError
from matmap.service.inference import SegmentResult
from matmap.service.ordered_window import InOrderWindow
from matmap.service.rpc import check_deadline, rpc, stage_timings, time_remaining

log = logging.getLogger(__name__)
SERVER_VERSION = "0.1.0"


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
        check_deadline(context, "decode")
        # Admission before decoding: a refused call costs no decode CPU.
        with self.state.limiter.slot(time_remaining(context), wait_beyond_queue=wait_beyond_queue,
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
        response.timings.CopyFrom(stage_timings(timings, t0))
        return response

    # --------------------------------------------------------------------------- RPCs
    @rpc("Segment")
    def Segment(self, request, context):
        return self._segment(request, context)

    @rpc("StreamSegment")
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

    @rpc("GetModelInfo")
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
                                           validation_samples=c.validation_samples, validation_data=c.validation_data,
                                           temperature=c.temperature or 0.0)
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
