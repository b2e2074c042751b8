from matmap.v1 import types_pb2 as _types_pb2
from matmap.v1 import segmentation_pb2 as _segmentation_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class PoseSource(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    POSE_SOURCE_UNSPECIFIED: _ClassVar[PoseSource]
    POSE_SOURCE_CLIENT: _ClassVar[PoseSource]
    CLIENT: _ClassVar[PoseSource]
    POSE_SOURCE_ODOMETRY: _ClassVar[PoseSource]
    ODOMETRY: _ClassVar[PoseSource]

class TrackingState(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    TRACKING_STATE_UNSPECIFIED: _ClassVar[TrackingState]
    TRACKING_UNSPECIFIED: _ClassVar[TrackingState]
    TRACKING_STATE_OK: _ClassVar[TrackingState]
    TRACKING_OK: _ClassVar[TrackingState]
    TRACKING_STATE_LOST: _ClassVar[TrackingState]
    TRACKING_LOST: _ClassVar[TrackingState]
    TRACKING_STATE_CLIENT_POSE: _ClassVar[TrackingState]
    TRACKING_CLIENT_POSE: _ClassVar[TrackingState]

class ExportFormat(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    EXPORT_FORMAT_UNSPECIFIED: _ClassVar[ExportFormat]
    EXPORT_FORMAT_POINTS_PLY: _ClassVar[ExportFormat]
    POINTS_PLY: _ClassVar[ExportFormat]
    EXPORT_FORMAT_MESH_PLY: _ClassVar[ExportFormat]
    MESH_PLY: _ClassVar[ExportFormat]
    EXPORT_FORMAT_VOXELS_NPZ: _ClassVar[ExportFormat]
    VOXELS_NPZ: _ClassVar[ExportFormat]
POSE_SOURCE_UNSPECIFIED: PoseSource
POSE_SOURCE_CLIENT: PoseSource
CLIENT: PoseSource
POSE_SOURCE_ODOMETRY: PoseSource
ODOMETRY: PoseSource
TRACKING_STATE_UNSPECIFIED: TrackingState
TRACKING_UNSPECIFIED: TrackingState
TRACKING_STATE_OK: TrackingState
TRACKING_OK: TrackingState
TRACKING_STATE_LOST: TrackingState
TRACKING_LOST: TrackingState
TRACKING_STATE_CLIENT_POSE: TrackingState
TRACKING_CLIENT_POSE: TrackingState
EXPORT_FORMAT_UNSPECIFIED: ExportFormat
EXPORT_FORMAT_POINTS_PLY: ExportFormat
POINTS_PLY: ExportFormat
EXPORT_FORMAT_MESH_PLY: ExportFormat
MESH_PLY: ExportFormat
EXPORT_FORMAT_VOXELS_NPZ: ExportFormat
VOXELS_NPZ: ExportFormat

class SessionConfig(_message.Message):
    __slots__ = ("intrinsics", "voxel_size_m", "min_depth_m", "max_depth_m", "pose_source", "max_voxels", "measurement_confidence", "probability_floor", "pixel_stride", "clearing_radius_m", "enable_tsdf", "name", "keyframes_only", "world_frame_id", "cameras")
    INTRINSICS_FIELD_NUMBER: _ClassVar[int]
    VOXEL_SIZE_M_FIELD_NUMBER: _ClassVar[int]
    MIN_DEPTH_M_FIELD_NUMBER: _ClassVar[int]
    MAX_DEPTH_M_FIELD_NUMBER: _ClassVar[int]
    POSE_SOURCE_FIELD_NUMBER: _ClassVar[int]
    MAX_VOXELS_FIELD_NUMBER: _ClassVar[int]
    MEASUREMENT_CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    PROBABILITY_FLOOR_FIELD_NUMBER: _ClassVar[int]
    PIXEL_STRIDE_FIELD_NUMBER: _ClassVar[int]
    CLEARING_RADIUS_M_FIELD_NUMBER: _ClassVar[int]
    ENABLE_TSDF_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    KEYFRAMES_ONLY_FIELD_NUMBER: _ClassVar[int]
    WORLD_FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    CAMERAS_FIELD_NUMBER: _ClassVar[int]
    intrinsics: _types_pb2.CameraIntrinsics
    voxel_size_m: float
    min_depth_m: float
    max_depth_m: float
    pose_source: PoseSource
    max_voxels: int
    measurement_confidence: float
    probability_floor: float
    pixel_stride: int
    clearing_radius_m: float
    enable_tsdf: bool
    name: str
    keyframes_only: bool
    world_frame_id: str
    cameras: _containers.RepeatedCompositeFieldContainer[NamedCamera]
    def __init__(self, intrinsics: _Optional[_Union[_types_pb2.CameraIntrinsics, _Mapping]] = ..., voxel_size_m: _Optional[float] = ..., min_depth_m: _Optional[float] = ..., max_depth_m: _Optional[float] = ..., pose_source: _Optional[_Union[PoseSource, str]] = ..., max_voxels: _Optional[int] = ..., measurement_confidence: _Optional[float] = ..., probability_floor: _Optional[float] = ..., pixel_stride: _Optional[int] = ..., clearing_radius_m: _Optional[float] = ..., enable_tsdf: _Optional[bool] = ..., name: _Optional[str] = ..., keyframes_only: _Optional[bool] = ..., world_frame_id: _Optional[str] = ..., cameras: _Optional[_Iterable[_Union[NamedCamera, _Mapping]]] = ...) -> None: ...

class NamedCamera(_message.Message):
    __slots__ = ("name", "intrinsics", "frame_id")
    NAME_FIELD_NUMBER: _ClassVar[int]
    INTRINSICS_FIELD_NUMBER: _ClassVar[int]
    FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    name: str
    intrinsics: _types_pb2.CameraIntrinsics
    frame_id: str
    def __init__(self, name: _Optional[str] = ..., intrinsics: _Optional[_Union[_types_pb2.CameraIntrinsics, _Mapping]] = ..., frame_id: _Optional[str] = ...) -> None: ...

class CreateSessionRequest(_message.Message):
    __slots__ = ("config", "session_id")
    CONFIG_FIELD_NUMBER: _ClassVar[int]
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    config: SessionConfig
    session_id: str
    def __init__(self, config: _Optional[_Union[SessionConfig, _Mapping]] = ..., session_id: _Optional[str] = ...) -> None: ...

class MapStatistics(_message.Message):
    __slots__ = ("voxels", "blocks", "bytes", "frames_integrated", "frames_received", "bounds")
    VOXELS_FIELD_NUMBER: _ClassVar[int]
    BLOCKS_FIELD_NUMBER: _ClassVar[int]
    BYTES_FIELD_NUMBER: _ClassVar[int]
    FRAMES_INTEGRATED_FIELD_NUMBER: _ClassVar[int]
    FRAMES_RECEIVED_FIELD_NUMBER: _ClassVar[int]
    BOUNDS_FIELD_NUMBER: _ClassVar[int]
    voxels: int
    blocks: int
    bytes: int
    frames_integrated: int
    frames_received: int
    bounds: AxisAlignedBox
    def __init__(self, voxels: _Optional[int] = ..., blocks: _Optional[int] = ..., bytes: _Optional[int] = ..., frames_integrated: _Optional[int] = ..., frames_received: _Optional[int] = ..., bounds: _Optional[_Union[AxisAlignedBox, _Mapping]] = ...) -> None: ...

class SessionInfo(_message.Message):
    __slots__ = ("session_id", "config", "stats", "created_unix_ns", "last_used_unix_ns", "model")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    CONFIG_FIELD_NUMBER: _ClassVar[int]
    STATS_FIELD_NUMBER: _ClassVar[int]
    CREATED_UNIX_NS_FIELD_NUMBER: _ClassVar[int]
    LAST_USED_UNIX_NS_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    config: SessionConfig
    stats: MapStatistics
    created_unix_ns: int
    last_used_unix_ns: int
    model: _types_pb2.ModelRef
    def __init__(self, session_id: _Optional[str] = ..., config: _Optional[_Union[SessionConfig, _Mapping]] = ..., stats: _Optional[_Union[MapStatistics, _Mapping]] = ..., created_unix_ns: _Optional[int] = ..., last_used_unix_ns: _Optional[int] = ..., model: _Optional[_Union[_types_pb2.ModelRef, _Mapping]] = ...) -> None: ...

class IntegrateFrameRequest(_message.Message):
    __slots__ = ("session_id", "frame", "camera_to_world", "return_labels", "segment_options")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    CAMERA_TO_WORLD_FIELD_NUMBER: _ClassVar[int]
    RETURN_LABELS_FIELD_NUMBER: _ClassVar[int]
    SEGMENT_OPTIONS_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    frame: _types_pb2.Frame
    camera_to_world: _types_pb2.Pose
    return_labels: bool
    segment_options: _segmentation_pb2.SegmentOptions
    def __init__(self, session_id: _Optional[str] = ..., frame: _Optional[_Union[_types_pb2.Frame, _Mapping]] = ..., camera_to_world: _Optional[_Union[_types_pb2.Pose, _Mapping]] = ..., return_labels: _Optional[bool] = ..., segment_options: _Optional[_Union[_segmentation_pb2.SegmentOptions, _Mapping]] = ...) -> None: ...

class IntegrateFrameResponse(_message.Message):
    __slots__ = ("session_id", "camera_to_world", "tracking", "integrated", "points_integrated", "voxels_updated", "stats", "timings", "labels", "timestamp_ns", "sequence", "duplicate", "model", "frame_id", "camera", "skip_reason")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    CAMERA_TO_WORLD_FIELD_NUMBER: _ClassVar[int]
    TRACKING_FIELD_NUMBER: _ClassVar[int]
    INTEGRATED_FIELD_NUMBER: _ClassVar[int]
    POINTS_INTEGRATED_FIELD_NUMBER: _ClassVar[int]
    VOXELS_UPDATED_FIELD_NUMBER: _ClassVar[int]
    STATS_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    DUPLICATE_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    CAMERA_FIELD_NUMBER: _ClassVar[int]
    SKIP_REASON_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    camera_to_world: _types_pb2.Pose
    tracking: TrackingState
    integrated: bool
    points_integrated: int
    voxels_updated: int
    stats: MapStatistics
    timings: _segmentation_pb2.StageTimings
    labels: _types_pb2.Image
    timestamp_ns: int
    sequence: int
    duplicate: bool
    model: _types_pb2.ModelRef
    frame_id: str
    camera: str
    skip_reason: str
    def __init__(self, session_id: _Optional[str] = ..., camera_to_world: _Optional[_Union[_types_pb2.Pose, _Mapping]] = ..., tracking: _Optional[_Union[TrackingState, str]] = ..., integrated: _Optional[bool] = ..., points_integrated: _Optional[int] = ..., voxels_updated: _Optional[int] = ..., stats: _Optional[_Union[MapStatistics, _Mapping]] = ..., timings: _Optional[_Union[_segmentation_pb2.StageTimings, _Mapping]] = ..., labels: _Optional[_Union[_types_pb2.Image, _Mapping]] = ..., timestamp_ns: _Optional[int] = ..., sequence: _Optional[int] = ..., duplicate: _Optional[bool] = ..., model: _Optional[_Union[_types_pb2.ModelRef, _Mapping]] = ..., frame_id: _Optional[str] = ..., camera: _Optional[str] = ..., skip_reason: _Optional[str] = ...) -> None: ...

class IntegrateFramesSummary(_message.Message):
    __slots__ = ("frames_received", "frames_integrated", "responses", "frames_duplicate", "model")
    FRAMES_RECEIVED_FIELD_NUMBER: _ClassVar[int]
    FRAMES_INTEGRATED_FIELD_NUMBER: _ClassVar[int]
    RESPONSES_FIELD_NUMBER: _ClassVar[int]
    FRAMES_DUPLICATE_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    frames_received: int
    frames_integrated: int
    responses: _containers.RepeatedCompositeFieldContainer[IntegrateFrameResponse]
    frames_duplicate: int
    model: _types_pb2.ModelRef
    def __init__(self, frames_received: _Optional[int] = ..., frames_integrated: _Optional[int] = ..., responses: _Optional[_Iterable[_Union[IntegrateFrameResponse, _Mapping]]] = ..., frames_duplicate: _Optional[int] = ..., model: _Optional[_Union[_types_pb2.ModelRef, _Mapping]] = ...) -> None: ...

class AxisAlignedBox(_message.Message):
    __slots__ = ("min", "max")
    MIN_FIELD_NUMBER: _ClassVar[int]
    MAX_FIELD_NUMBER: _ClassVar[int]
    min: _types_pb2.Vector3
    max: _types_pb2.Vector3
    def __init__(self, min: _Optional[_Union[_types_pb2.Vector3, _Mapping]] = ..., max: _Optional[_Union[_types_pb2.Vector3, _Mapping]] = ...) -> None: ...

class OrientedBox(_message.Message):
    __slots__ = ("center", "extent", "rotation")
    CENTER_FIELD_NUMBER: _ClassVar[int]
    EXTENT_FIELD_NUMBER: _ClassVar[int]
    ROTATION_FIELD_NUMBER: _ClassVar[int]
    center: _types_pb2.Vector3
    extent: _types_pb2.Vector3
    rotation: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, center: _Optional[_Union[_types_pb2.Vector3, _Mapping]] = ..., extent: _Optional[_Union[_types_pb2.Vector3, _Mapping]] = ..., rotation: _Optional[_Iterable[float]] = ...) -> None: ...

class Sphere(_message.Message):
    __slots__ = ("center", "radius")
    CENTER_FIELD_NUMBER: _ClassVar[int]
    RADIUS_FIELD_NUMBER: _ClassVar[int]
    center: _types_pb2.Vector3
    radius: float
    def __init__(self, center: _Optional[_Union[_types_pb2.Vector3, _Mapping]] = ..., radius: _Optional[float] = ...) -> None: ...

class QueryRegionRequest(_message.Message):
    __slots__ = ("session_id", "box", "oriented_box", "sphere", "point", "min_observations", "min_confidence", "return_voxels")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    BOX_FIELD_NUMBER: _ClassVar[int]
    ORIENTED_BOX_FIELD_NUMBER: _ClassVar[int]
    SPHERE_FIELD_NUMBER: _ClassVar[int]
    POINT_FIELD_NUMBER: _ClassVar[int]
    MIN_OBSERVATIONS_FIELD_NUMBER: _ClassVar[int]
    MIN_CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    RETURN_VOXELS_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    box: AxisAlignedBox
    oriented_box: OrientedBox
    sphere: Sphere
    point: _types_pb2.Vector3
    min_observations: int
    min_confidence: float
    return_voxels: bool
    def __init__(self, session_id: _Optional[str] = ..., box: _Optional[_Union[AxisAlignedBox, _Mapping]] = ..., oriented_box: _Optional[_Union[OrientedBox, _Mapping]] = ..., sphere: _Optional[_Union[Sphere, _Mapping]] = ..., point: _Optional[_Union[_types_pb2.Vector3, _Mapping]] = ..., min_observations: _Optional[int] = ..., min_confidence: _Optional[float] = ..., return_voxels: _Optional[bool] = ...) -> None: ...

class ClassSummary(_message.Message):
    __slots__ = ("class_index", "class_name", "voxel_count", "volume_m3", "mean_posterior")
    CLASS_INDEX_FIELD_NUMBER: _ClassVar[int]
    CLASS_NAME_FIELD_NUMBER: _ClassVar[int]
    VOXEL_COUNT_FIELD_NUMBER: _ClassVar[int]
    VOLUME_M3_FIELD_NUMBER: _ClassVar[int]
    MEAN_POSTERIOR_FIELD_NUMBER: _ClassVar[int]
    class_index: int
    class_name: str
    voxel_count: int
    volume_m3: float
    mean_posterior: float
    def __init__(self, class_index: _Optional[int] = ..., class_name: _Optional[str] = ..., voxel_count: _Optional[int] = ..., volume_m3: _Optional[float] = ..., mean_posterior: _Optional[float] = ...) -> None: ...

class Voxel(_message.Message):
    __slots__ = ("center", "label", "confidence", "observations")
    CENTER_FIELD_NUMBER: _ClassVar[int]
    LABEL_FIELD_NUMBER: _ClassVar[int]
    CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    OBSERVATIONS_FIELD_NUMBER: _ClassVar[int]
    center: _types_pb2.Vector3
    label: int
    confidence: float
    observations: int
    def __init__(self, center: _Optional[_Union[_types_pb2.Vector3, _Mapping]] = ..., label: _Optional[int] = ..., confidence: _Optional[float] = ..., observations: _Optional[int] = ...) -> None: ...

class QueryRegionResponse(_message.Message):
    __slots__ = ("voxel_count", "classes", "dominant_class", "dominant_class_name", "dominant_confidence", "mean_entropy", "voxels", "empty", "model")
    VOXEL_COUNT_FIELD_NUMBER: _ClassVar[int]
    CLASSES_FIELD_NUMBER: _ClassVar[int]
    DOMINANT_CLASS_FIELD_NUMBER: _ClassVar[int]
    DOMINANT_CLASS_NAME_FIELD_NUMBER: _ClassVar[int]
    DOMINANT_CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    MEAN_ENTROPY_FIELD_NUMBER: _ClassVar[int]
    VOXELS_FIELD_NUMBER: _ClassVar[int]
    EMPTY_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    voxel_count: int
    classes: _containers.RepeatedCompositeFieldContainer[ClassSummary]
    dominant_class: int
    dominant_class_name: str
    dominant_confidence: float
    mean_entropy: float
    voxels: _containers.RepeatedCompositeFieldContainer[Voxel]
    empty: bool
    model: _types_pb2.ModelRef
    def __init__(self, voxel_count: _Optional[int] = ..., classes: _Optional[_Iterable[_Union[ClassSummary, _Mapping]]] = ..., dominant_class: _Optional[int] = ..., dominant_class_name: _Optional[str] = ..., dominant_confidence: _Optional[float] = ..., mean_entropy: _Optional[float] = ..., voxels: _Optional[_Iterable[_Union[Voxel, _Mapping]]] = ..., empty: _Optional[bool] = ..., model: _Optional[_Union[_types_pb2.ModelRef, _Mapping]] = ...) -> None: ...

class ExportMapRequest(_message.Message):
    __slots__ = ("session_id", "format", "chunk_bytes")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    FORMAT_FIELD_NUMBER: _ClassVar[int]
    CHUNK_BYTES_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    format: ExportFormat
    chunk_bytes: int
    def __init__(self, session_id: _Optional[str] = ..., format: _Optional[_Union[ExportFormat, str]] = ..., chunk_bytes: _Optional[int] = ...) -> None: ...

class ExportChunk(_message.Message):
    __slots__ = ("data", "offset", "total_bytes", "last", "model")
    DATA_FIELD_NUMBER: _ClassVar[int]
    OFFSET_FIELD_NUMBER: _ClassVar[int]
    TOTAL_BYTES_FIELD_NUMBER: _ClassVar[int]
    LAST_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    data: bytes
    offset: int
    total_bytes: int
    last: bool
    model: _types_pb2.ModelRef
    def __init__(self, data: _Optional[bytes] = ..., offset: _Optional[int] = ..., total_bytes: _Optional[int] = ..., last: _Optional[bool] = ..., model: _Optional[_Union[_types_pb2.ModelRef, _Mapping]] = ...) -> None: ...

class SaveSessionRequest(_message.Message):
    __slots__ = ("session_id",)
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    def __init__(self, session_id: _Optional[str] = ...) -> None: ...

class SaveSessionResponse(_message.Message):
    __slots__ = ("snapshot_id", "bytes", "sha256", "model")
    SNAPSHOT_ID_FIELD_NUMBER: _ClassVar[int]
    BYTES_FIELD_NUMBER: _ClassVar[int]
    SHA256_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    snapshot_id: str
    bytes: int
    sha256: str
    model: _types_pb2.ModelRef
    def __init__(self, snapshot_id: _Optional[str] = ..., bytes: _Optional[int] = ..., sha256: _Optional[str] = ..., model: _Optional[_Union[_types_pb2.ModelRef, _Mapping]] = ...) -> None: ...

class LoadSessionRequest(_message.Message):
    __slots__ = ("snapshot_id", "session_id")
    SNAPSHOT_ID_FIELD_NUMBER: _ClassVar[int]
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    snapshot_id: str
    session_id: str
    def __init__(self, snapshot_id: _Optional[str] = ..., session_id: _Optional[str] = ...) -> None: ...

class CloseSessionRequest(_message.Message):
    __slots__ = ("session_id", "save")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    SAVE_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    save: bool
    def __init__(self, session_id: _Optional[str] = ..., save: _Optional[bool] = ...) -> None: ...

class CloseSessionResponse(_message.Message):
    __slots__ = ("snapshot_id", "model")
    SNAPSHOT_ID_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    snapshot_id: str
    model: _types_pb2.ModelRef
    def __init__(self, snapshot_id: _Optional[str] = ..., model: _Optional[_Union[_types_pb2.ModelRef, _Mapping]] = ...) -> None: ...

class ListSessionsRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ListSessionsResponse(_message.Message):
    __slots__ = ("sessions", "model")
    SESSIONS_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    sessions: _containers.RepeatedCompositeFieldContainer[SessionInfo]
    model: _types_pb2.ModelRef
    def __init__(self, sessions: _Optional[_Iterable[_Union[SessionInfo, _Mapping]]] = ..., model: _Optional[_Union[_types_pb2.ModelRef, _Mapping]] = ...) -> None: ...

class GetSessionRequest(_message.Message):
    __slots__ = ("session_id",)
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    def __init__(self, session_id: _Optional[str] = ...) -> None: ...

class GetSessionResponse(_message.Message):
    __slots__ = ("session", "model")
    SESSION_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    session: SessionInfo
    model: _types_pb2.ModelRef
    def __init__(self, session: _Optional[_Union[SessionInfo, _Mapping]] = ..., model: _Optional[_Union[_types_pb2.ModelRef, _Mapping]] = ...) -> None: ...

class IntegrateStreamRequest(_message.Message):
    __slots__ = ("frame",)
    FRAME_FIELD_NUMBER: _ClassVar[int]
    frame: IntegrateFrameRequest
    def __init__(self, frame: _Optional[_Union[IntegrateFrameRequest, _Mapping]] = ...) -> None: ...

class FrameError(_message.Message):
    __slots__ = ("code", "code_name", "message", "reason", "field_violations", "retry_after_s")
    CODE_FIELD_NUMBER: _ClassVar[int]
    CODE_NAME_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    FIELD_VIOLATIONS_FIELD_NUMBER: _ClassVar[int]
    RETRY_AFTER_S_FIELD_NUMBER: _ClassVar[int]
    code: int
    code_name: str
    message: str
    reason: str
    field_violations: _containers.RepeatedCompositeFieldContainer[FieldViolation]
    retry_after_s: float
    def __init__(self, code: _Optional[int] = ..., code_name: _Optional[str] = ..., message: _Optional[str] = ..., reason: _Optional[str] = ..., field_violations: _Optional[_Iterable[_Union[FieldViolation, _Mapping]]] = ..., retry_after_s: _Optional[float] = ...) -> None: ...

class FieldViolation(_message.Message):
    __slots__ = ("field", "description")
    FIELD_FIELD_NUMBER: _ClassVar[int]
    DESCRIPTION_FIELD_NUMBER: _ClassVar[int]
    field: str
    description: str
    def __init__(self, field: _Optional[str] = ..., description: _Optional[str] = ...) -> None: ...

class IntegrateStreamResponse(_message.Message):
    __slots__ = ("index", "sequence", "timestamp_ns", "result", "error", "model")
    INDEX_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    RESULT_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    index: int
    sequence: int
    timestamp_ns: int
    result: IntegrateFrameResponse
    error: FrameError
    model: _types_pb2.ModelRef
    def __init__(self, index: _Optional[int] = ..., sequence: _Optional[int] = ..., timestamp_ns: _Optional[int] = ..., result: _Optional[_Union[IntegrateFrameResponse, _Mapping]] = ..., error: _Optional[_Union[FrameError, _Mapping]] = ..., model: _Optional[_Union[_types_pb2.ModelRef, _Mapping]] = ...) -> None: ...
