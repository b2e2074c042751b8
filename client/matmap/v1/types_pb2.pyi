from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Encoding(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ENCODING_UNSPECIFIED: _ClassVar[Encoding]
    ENCODING_RGB8: _ClassVar[Encoding]
    RGB8: _ClassVar[Encoding]
    ENCODING_BGR8: _ClassVar[Encoding]
    BGR8: _ClassVar[Encoding]
    ENCODING_MONO8: _ClassVar[Encoding]
    MONO8: _ClassVar[Encoding]
    ENCODING_DEPTH_16UC1: _ClassVar[Encoding]
    DEPTH_16UC1: _ClassVar[Encoding]
    ENCODING_DEPTH_32FC1: _ClassVar[Encoding]
    DEPTH_32FC1: _ClassVar[Encoding]
    ENCODING_PNG: _ClassVar[Encoding]
    PNG: _ClassVar[Encoding]
    ENCODING_JPEG: _ClassVar[Encoding]
    JPEG: _ClassVar[Encoding]
    ENCODING_LABELS_8UC1: _ClassVar[Encoding]
    LABELS_8UC1: _ClassVar[Encoding]

class DistortionModel(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    DISTORTION_MODEL_UNSPECIFIED: _ClassVar[DistortionModel]
    DISTORTION_MODEL_PLUMB_BOB: _ClassVar[DistortionModel]
    DISTORTION_MODEL_RATIONAL_POLYNOMIAL: _ClassVar[DistortionModel]
ENCODING_UNSPECIFIED: Encoding
ENCODING_RGB8: Encoding
RGB8: Encoding
ENCODING_BGR8: Encoding
BGR8: Encoding
ENCODING_MONO8: Encoding
MONO8: Encoding
ENCODING_DEPTH_16UC1: Encoding
DEPTH_16UC1: Encoding
ENCODING_DEPTH_32FC1: Encoding
DEPTH_32FC1: Encoding
ENCODING_PNG: Encoding
PNG: Encoding
ENCODING_JPEG: Encoding
JPEG: Encoding
ENCODING_LABELS_8UC1: Encoding
LABELS_8UC1: Encoding
DISTORTION_MODEL_UNSPECIFIED: DistortionModel
DISTORTION_MODEL_PLUMB_BOB: DistortionModel
DISTORTION_MODEL_RATIONAL_POLYNOMIAL: DistortionModel

class Image(_message.Message):
    __slots__ = ("width", "height", "encoding", "data", "depth_scale")
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    ENCODING_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    DEPTH_SCALE_FIELD_NUMBER: _ClassVar[int]
    width: int
    height: int
    encoding: Encoding
    data: bytes
    depth_scale: float
    def __init__(self, width: _Optional[int] = ..., height: _Optional[int] = ..., encoding: _Optional[_Union[Encoding, str]] = ..., data: _Optional[bytes] = ..., depth_scale: _Optional[float] = ...) -> None: ...

class CameraIntrinsics(_message.Message):
    __slots__ = ("width", "height", "fx", "fy", "cx", "cy", "skew", "distortion")
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    FX_FIELD_NUMBER: _ClassVar[int]
    FY_FIELD_NUMBER: _ClassVar[int]
    CX_FIELD_NUMBER: _ClassVar[int]
    CY_FIELD_NUMBER: _ClassVar[int]
    SKEW_FIELD_NUMBER: _ClassVar[int]
    DISTORTION_FIELD_NUMBER: _ClassVar[int]
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    skew: float
    distortion: Distortion
    def __init__(self, width: _Optional[int] = ..., height: _Optional[int] = ..., fx: _Optional[float] = ..., fy: _Optional[float] = ..., cx: _Optional[float] = ..., cy: _Optional[float] = ..., skew: _Optional[float] = ..., distortion: _Optional[_Union[Distortion, _Mapping]] = ...) -> None: ...

class Distortion(_message.Message):
    __slots__ = ("model", "coefficients")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    COEFFICIENTS_FIELD_NUMBER: _ClassVar[int]
    model: DistortionModel
    coefficients: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, model: _Optional[_Union[DistortionModel, str]] = ..., coefficients: _Optional[_Iterable[float]] = ...) -> None: ...

class Pose(_message.Message):
    __slots__ = ("matrix", "frame_id", "child_frame_id")
    MATRIX_FIELD_NUMBER: _ClassVar[int]
    FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    CHILD_FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    matrix: _containers.RepeatedScalarFieldContainer[float]
    frame_id: str
    child_frame_id: str
    def __init__(self, matrix: _Optional[_Iterable[float]] = ..., frame_id: _Optional[str] = ..., child_frame_id: _Optional[str] = ...) -> None: ...

class Frame(_message.Message):
    __slots__ = ("color", "depth", "timestamp_ns", "sequence", "frame_id", "camera")
    COLOR_FIELD_NUMBER: _ClassVar[int]
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    CAMERA_FIELD_NUMBER: _ClassVar[int]
    color: Image
    depth: Image
    timestamp_ns: int
    sequence: int
    frame_id: str
    camera: str
    def __init__(self, color: _Optional[_Union[Image, _Mapping]] = ..., depth: _Optional[_Union[Image, _Mapping]] = ..., timestamp_ns: _Optional[int] = ..., sequence: _Optional[int] = ..., frame_id: _Optional[str] = ..., camera: _Optional[str] = ...) -> None: ...

class ModelRef(_message.Message):
    __slots__ = ("id", "version", "sha256")
    ID_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    SHA256_FIELD_NUMBER: _ClassVar[int]
    id: str
    version: str
    sha256: str
    def __init__(self, id: _Optional[str] = ..., version: _Optional[str] = ..., sha256: _Optional[str] = ...) -> None: ...

class Vector3(_message.Message):
    __slots__ = ("x", "y", "z")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    z: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ...) -> None: ...
