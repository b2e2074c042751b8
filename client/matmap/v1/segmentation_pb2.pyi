from matmap.v1 import types_pb2 as _types_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class SegmentOptions(_message.Message):
    __slots__ = ("label_encoding", "return_probabilities", "return_confidence", "working_width", "working_height", "disable_crf")
    LABEL_ENCODING_FIELD_NUMBER: _ClassVar[int]
    RETURN_PROBABILITIES_FIELD_NUMBER: _ClassVar[int]
    RETURN_CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    WORKING_WIDTH_FIELD_NUMBER: _ClassVar[int]
    WORKING_HEIGHT_FIELD_NUMBER: _ClassVar[int]
    DISABLE_CRF_FIELD_NUMBER: _ClassVar[int]
    label_encoding: _types_pb2.Encoding
    return_probabilities: bool
    return_confidence: bool
    working_width: int
    working_height: int
    disable_crf: bool
    def __init__(self, label_encoding: _Optional[_Union[_types_pb2.Encoding, str]] = ..., return_probabilities: _Optional[bool] = ..., return_confidence: _Optional[bool] = ..., working_width: _Optional[int] = ..., working_height: _Optional[int] = ..., disable_crf: _Optional[bool] = ...) -> None: ...

class SegmentRequest(_message.Message):
    __slots__ = ("image", "options", "timestamp_ns", "sequence")
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    image: _types_pb2.Image
    options: SegmentOptions
    timestamp_ns: int
    sequence: int
    def __init__(self, image: _Optional[_Union[_types_pb2.Image, _Mapping]] = ..., options: _Optional[_Union[SegmentOptions, _Mapping]] = ..., timestamp_ns: _Optional[int] = ..., sequence: _Optional[int] = ...) -> None: ...

class StageTimings(_message.Message):
    __slots__ = ("decode_ms", "inference_ms", "integration_ms", "total_ms")
    DECODE_MS_FIELD_NUMBER: _ClassVar[int]
    INFERENCE_MS_FIELD_NUMBER: _ClassVar[int]
    INTEGRATION_MS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_MS_FIELD_NUMBER: _ClassVar[int]
    decode_ms: float
    inference_ms: float
    integration_ms: float
    total_ms: float
    def __init__(self, decode_ms: _Optional[float] = ..., inference_ms: _Optional[float] = ..., integration_ms: _Optional[float] = ..., total_ms: _Optional[float] = ...) -> None: ...

class SegmentResponse(_message.Message):
    __slots__ = ("labels", "probabilities", "num_classes", "confidence", "timings", "timestamp_ns", "sequence", "class_fractions", "probabilities_width", "probabilities_height", "model")
    LABELS_FIELD_NUMBER: _ClassVar[int]
    PROBABILITIES_FIELD_NUMBER: _ClassVar[int]
    NUM_CLASSES_FIELD_NUMBER: _ClassVar[int]
    CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    CLASS_FRACTIONS_FIELD_NUMBER: _ClassVar[int]
    PROBABILITIES_WIDTH_FIELD_NUMBER: _ClassVar[int]
    PROBABILITIES_HEIGHT_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    labels: _types_pb2.Image
    probabilities: bytes
    num_classes: int
    confidence: _types_pb2.Image
    timings: StageTimings
    timestamp_ns: int
    sequence: int
    class_fractions: _containers.RepeatedScalarFieldContainer[float]
    probabilities_width: int
    probabilities_height: int
    model: _types_pb2.ModelRef
    def __init__(self, labels: _Optional[_Union[_types_pb2.Image, _Mapping]] = ..., probabilities: _Optional[bytes] = ..., num_classes: _Optional[int] = ..., confidence: _Optional[_Union[_types_pb2.Image, _Mapping]] = ..., timings: _Optional[_Union[StageTimings, _Mapping]] = ..., timestamp_ns: _Optional[int] = ..., sequence: _Optional[int] = ..., class_fractions: _Optional[_Iterable[float]] = ..., probabilities_width: _Optional[int] = ..., probabilities_height: _Optional[int] = ..., model: _Optional[_Union[_types_pb2.ModelRef, _Mapping]] = ...) -> None: ...

class GetModelInfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class Color(_message.Message):
    __slots__ = ("r", "g", "b")
    R_FIELD_NUMBER: _ClassVar[int]
    G_FIELD_NUMBER: _ClassVar[int]
    B_FIELD_NUMBER: _ClassVar[int]
    r: int
    g: int
    b: int
    def __init__(self, r: _Optional[int] = ..., g: _Optional[int] = ..., b: _Optional[int] = ...) -> None: ...

class ModelInfo(_message.Message):
    __slots__ = ("classes", "palette", "arch", "crf_iterations", "working_width", "working_height", "max_pixels", "training", "server_version", "onnxruntime_version", "model_sha256", "execution_providers", "class_info", "temperature", "default_measurement_confidence", "validation_json", "model")
    CLASSES_FIELD_NUMBER: _ClassVar[int]
    PALETTE_FIELD_NUMBER: _ClassVar[int]
    ARCH_FIELD_NUMBER: _ClassVar[int]
    CRF_ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    WORKING_WIDTH_FIELD_NUMBER: _ClassVar[int]
    WORKING_HEIGHT_FIELD_NUMBER: _ClassVar[int]
    MAX_PIXELS_FIELD_NUMBER: _ClassVar[int]
    TRAINING_FIELD_NUMBER: _ClassVar[int]
    SERVER_VERSION_FIELD_NUMBER: _ClassVar[int]
    ONNXRUNTIME_VERSION_FIELD_NUMBER: _ClassVar[int]
    MODEL_SHA256_FIELD_NUMBER: _ClassVar[int]
    EXECUTION_PROVIDERS_FIELD_NUMBER: _ClassVar[int]
    CLASS_INFO_FIELD_NUMBER: _ClassVar[int]
    TEMPERATURE_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_MEASUREMENT_CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    VALIDATION_JSON_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    classes: _containers.RepeatedScalarFieldContainer[str]
    palette: _containers.RepeatedCompositeFieldContainer[Color]
    arch: str
    crf_iterations: int
    working_width: int
    working_height: int
    max_pixels: int
    training: str
    server_version: str
    onnxruntime_version: str
    model_sha256: str
    execution_providers: _containers.RepeatedScalarFieldContainer[str]
    class_info: _containers.RepeatedCompositeFieldContainer[ClassInfo]
    temperature: float
    default_measurement_confidence: float
    validation_json: str
    model: _types_pb2.ModelRef
    def __init__(self, classes: _Optional[_Iterable[str]] = ..., palette: _Optional[_Iterable[_Union[Color, _Mapping]]] = ..., arch: _Optional[str] = ..., crf_iterations: _Optional[int] = ..., working_width: _Optional[int] = ..., working_height: _Optional[int] = ..., max_pixels: _Optional[int] = ..., training: _Optional[str] = ..., server_version: _Optional[str] = ..., onnxruntime_version: _Optional[str] = ..., model_sha256: _Optional[str] = ..., execution_providers: _Optional[_Iterable[str]] = ..., class_info: _Optional[_Iterable[_Union[ClassInfo, _Mapping]]] = ..., temperature: _Optional[float] = ..., default_measurement_confidence: _Optional[float] = ..., validation_json: _Optional[str] = ..., model: _Optional[_Union[_types_pb2.ModelRef, _Mapping]] = ...) -> None: ...

class ClassInfo(_message.Message):
    __slots__ = ("name", "trained", "has_validation", "validation_accuracy", "validation_samples", "validation_data", "temperature")
    NAME_FIELD_NUMBER: _ClassVar[int]
    TRAINED_FIELD_NUMBER: _ClassVar[int]
    HAS_VALIDATION_FIELD_NUMBER: _ClassVar[int]
    VALIDATION_ACCURACY_FIELD_NUMBER: _ClassVar[int]
    VALIDATION_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    VALIDATION_DATA_FIELD_NUMBER: _ClassVar[int]
    TEMPERATURE_FIELD_NUMBER: _ClassVar[int]
    name: str
    trained: bool
    has_validation: bool
    validation_accuracy: float
    validation_samples: int
    validation_data: str
    temperature: float
    def __init__(self, name: _Optional[str] = ..., trained: _Optional[bool] = ..., has_validation: _Optional[bool] = ..., validation_accuracy: _Optional[float] = ..., validation_samples: _Optional[int] = ..., validation_data: _Optional[str] = ..., temperature: _Optional[float] = ...) -> None: ...
