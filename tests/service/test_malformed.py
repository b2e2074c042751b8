"""A table of malformed requests, each with its expected status code and the field its message
must name; afterwards the server still serves and the session's map is bit-for-bit unchanged."""
from __future__ import annotations

import io
import struct
import zlib

import cv2
import grpc
import numpy as np
import pytest

from svc_fixtures import client, running, tiny_model_dir  # noqa: F401 (fixtures)
from svc_helpers import INTRINSICS, translation, wall_frame
from svc_tiny_model import palette_image

from matmap.v1 import mapping_pb2, segmentation_pb2, types_pb2
from matmap.service import frames
from matmap.client import intrinsics_message

E = types_pb2
OK_RGB = palette_image(0, 60, 80)
OK_DEPTH = np.full((60, 80), 1000, np.uint16)
UNKNOWN_ID = "0123456789abcdef0123456789abcdef"


def png_header_only(width: int, height: int) -> bytes:
    """A PNG signature + IHDR claiming width x height, no pixel data (a 'bomb' header)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return b"\x89PNG\r\n\x1a\n" + chunk


def png8(array: np.ndarray) -> bytes:
    return cv2.imencode(".png", array)[1].tobytes()


def color(**kw) -> types_pb2.Image:
    msg = frames.color_image(OK_RGB)
    for key, value in kw.items():
        setattr(msg, key, value)
    return msg


def depth(**kw) -> types_pb2.Image:
    msg = frames.depth_image(OK_DEPTH, E.ENCODING_DEPTH_16UC1, 1000.0)
    for key, value in kw.items():
        setattr(msg, key, value)
    return msg


def pose(matrix) -> types_pb2.Pose:
    return types_pb2.Pose(matrix=[float(v) for v in np.asarray(matrix, np.float64).reshape(-1)])


def seg(image=None, **options) -> segmentation_pb2.SegmentRequest:
    request = segmentation_pb2.SegmentRequest(options=segmentation_pb2.SegmentOptions(**options))
    if image is not None:
        request.image.CopyFrom(image)
    return request


def frame_req(sid, *, color_msg="ok", depth_msg="ok", pose_msg="ok", frame=True) -> mapping_pb2.IntegrateFrameRequest:
    request = mapping_pb2.IntegrateFrameRequest(session_id=sid)
    if frame:
        request.frame.SetInParent()
        if color_msg is not None:
            request.frame.color.CopyFrom(color() if color_msg == "ok" else color_msg)
        if depth_msg is not None:
            request.frame.depth.CopyFrom(depth() if depth_msg == "ok" else depth_msg)
    if pose_msg is not None:
        request.camera_to_world.CopyFrom(pose(np.eye(4)) if pose_msg == "ok" else pose_msg)
    return request


def config(**kw) -> mapping_pb2.CreateSessionRequest:
    intr = intrinsics_message(INTRINSICS)
    for key in [k for k in kw if k.startswith("k_")]:
        setattr(intr, key[2:], kw.pop(key))
    return mapping_pb2.CreateSessionRequest(config=mapping_pb2.SessionConfig(intrinsics=intr, **kw))


def scaled(s):
    m = np.eye(4)
    m[:3, :3] *= s
    return m


def reflection():
    m = np.eye(4)
    m[0, 0] = -1
    return m


def rotated_x(deg):
    m = np.eye(4)
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    m[1:3, 1:3] = [[c, -s], [s, c]]
    return m


SID = "{sid}"  # replaced by the live session id
NaN = float("nan")

# (name, rpc, request factory(sid), expected code, text the message must contain)
CASES = [
    # ---- Segment
    ("seg: image missing", "Segment", lambda s: seg(), "INVALID_ARGUMENT", "image"),
    ("seg: raw bytes != w*h*3", "Segment", lambda s: seg(color(data=b"\0" * 100)), "INVALID_ARGUMENT", "image.data"),
    ("seg: raw without size", "Segment", lambda s: seg(color(width=0)), "INVALID_ARGUMENT", "image"),
    ("seg: encoding unspecified", "Segment", lambda s: seg(color(encoding=E.ENCODING_UNSPECIFIED)), "INVALID_ARGUMENT",
     "image.encoding"),
    ("seg: depth encoding as colour", "Segment", lambda s: seg(color(encoding=E.ENCODING_DEPTH_16UC1)), "INVALID_ARGUMENT",
     "image.encoding"),
    ("seg: empty data", "Segment", lambda s: seg(color(data=b"")), "INVALID_ARGUMENT", "image.data"),
    ("seg: not a PNG", "Segment", lambda s: seg(color(encoding=E.ENCODING_PNG, data=b"hello world, not a png file")),
     "INVALID_ARGUMENT", "image.data"),
    ("seg: undecodable PNG", "Segment", lambda s: seg(color(encoding=E.ENCODING_PNG, data=png_header_only(80, 60) + b"\0" * 64)),
     "INVALID_ARGUMENT", "image.data"),
    ("seg: PNG bomb over pixel limit", "Segment",
     lambda s: seg(color(encoding=E.ENCODING_PNG, width=0, height=0, data=png_header_only(100_000, 100_000))),
     "INVALID_ARGUMENT", "exceeds the limit"),
    ("seg: raw over pixel limit", "Segment", lambda s: seg(color(width=5000, height=5000, data=b"\0" * 10)),
     "INVALID_ARGUMENT", "exceeds the limit"),
    ("seg: JPEG garbage", "Segment", lambda s: seg(color(encoding=E.ENCODING_JPEG, data=b"\xff\xd8\xff\xe0garbage")),
     "INVALID_ARGUMENT", "image.data"),
    ("seg: PNG size disagrees", "Segment",
     lambda s: seg(color(encoding=E.ENCODING_PNG, width=10, height=10, data=png8(OK_RGB))), "INVALID_ARGUMENT", "declared 10x10"),
    ("seg: label encoding JPEG", "Segment", lambda s: seg(color(), label_encoding=E.ENCODING_JPEG), "INVALID_ARGUMENT",
     "options.label_encoding"),
    ("seg: working width 5", "Segment", lambda s: seg(color(), working_width=5), "INVALID_ARGUMENT",
     "options.working_width"),
    # ---- CreateSession
    ("create: no config", "CreateSession", lambda s: mapping_pb2.CreateSessionRequest(), "INVALID_ARGUMENT", "config"),
    ("create: no intrinsics", "CreateSession",
     lambda s: mapping_pb2.CreateSessionRequest(config=mapping_pb2.SessionConfig(voxel_size_m=0.02)),
     "INVALID_ARGUMENT", "config.intrinsics"),
    ("create: fx NaN", "CreateSession", lambda s: config(k_fx=NaN), "INVALID_ARGUMENT", "config.intrinsics.fx"),
    ("create: fy 0", "CreateSession", lambda s: config(k_fy=0.0), "INVALID_ARGUMENT", "config.intrinsics.fy"),
    ("create: fx negative", "CreateSession", lambda s: config(k_fx=-500.0), "INVALID_ARGUMENT", "config.intrinsics.fx"),
    ("create: cx outside", "CreateSession", lambda s: config(k_cx=1e6), "INVALID_ARGUMENT", "config.intrinsics.cx"),
    ("create: width 0", "CreateSession", lambda s: config(k_width=0), "INVALID_ARGUMENT", "config.intrinsics.width"),
    ("create: voxel size < 0", "CreateSession", lambda s: config(voxel_size_m=-0.1), "INVALID_ARGUMENT",
     "config.voxel_size_m"),
    ("create: voxel size inf", "CreateSession", lambda s: config(voxel_size_m=float("inf")), "INVALID_ARGUMENT",
     "config.voxel_size_m"),
    ("create: min >= max depth", "CreateSession", lambda s: config(min_depth_m=3.0, max_depth_m=2.0),
     "INVALID_ARGUMENT", "config.max_depth_m"),
    ("create: max_voxels over cap", "CreateSession", lambda s: config(max_voxels=10**12), "INVALID_ARGUMENT",
     "config.max_voxels"),
    ("create: confidence 1.5", "CreateSession", lambda s: config(measurement_confidence=1.5), "INVALID_ARGUMENT",
     "config.measurement_confidence"),
    ("create: floor 0.5", "CreateSession", lambda s: config(probability_floor=0.5), "INVALID_ARGUMENT",
     "config.probability_floor"),
    ("create: pose source 7", "CreateSession", lambda s: config(pose_source=7), "INVALID_ARGUMENT",
     "config.pose_source"),
    ("create: stride 1000", "CreateSession", lambda s: config(pixel_stride=1000), "INVALID_ARGUMENT",
     "config.pixel_stride"),
    ("create: TSDF with skew", "CreateSession", lambda s: config(enable_tsdf=True, k_skew=0.5), "INVALID_ARGUMENT",
     "config.intrinsics.skew"),
    ("create: bad requested id", "CreateSession",
     lambda s: mapping_pb2.CreateSessionRequest(config=config().config, session_id="../../etc"),
     "INVALID_ARGUMENT", "session_id"),
    ("create: id in use", "CreateSession",
     lambda s: mapping_pb2.CreateSessionRequest(config=config().config, session_id=s), "ALREADY_EXISTS", "session_id"),
    # ---- IntegrateFrame
    ("frame: unknown session", "IntegrateFrame", lambda s: frame_req(UNKNOWN_ID), "NOT_FOUND", "session_id"),
    ("frame: malformed session id", "IntegrateFrame", lambda s: frame_req("xyz"), "INVALID_ARGUMENT", "session_id"),
    ("frame: empty session id", "IntegrateFrame", lambda s: frame_req(""), "INVALID_ARGUMENT", "session_id"),
    ("frame: no frame", "IntegrateFrame", lambda s: frame_req(s, frame=False), "INVALID_ARGUMENT", "frame"),
    ("frame: no colour", "IntegrateFrame", lambda s: frame_req(s, color_msg=None), "INVALID_ARGUMENT", "frame.color"),
    ("frame: no depth", "IntegrateFrame", lambda s: frame_req(s, depth_msg=None), "INVALID_ARGUMENT", "frame.depth"),
    ("frame: depth_scale 0", "IntegrateFrame", lambda s: frame_req(s, depth_msg=depth(depth_scale=0.0)),
     "INVALID_ARGUMENT", "frame.depth.depth_scale"),
    ("frame: depth_scale -1", "IntegrateFrame", lambda s: frame_req(s, depth_msg=depth(depth_scale=-1.0)),
     "INVALID_ARGUMENT", "frame.depth.depth_scale"),
    ("frame: depth_scale NaN", "IntegrateFrame", lambda s: frame_req(s, depth_msg=depth(depth_scale=NaN)),
     "INVALID_ARGUMENT", "frame.depth.depth_scale"),
    ("frame: depth size != intrinsics", "IntegrateFrame",
     lambda s: frame_req(s, depth_msg=frames.depth_image(np.full((30, 40), 1000, np.uint16), E.ENCODING_DEPTH_16UC1)),
     "INVALID_ARGUMENT", "does not match the session intrinsics"),
    ("frame: depth bytes != w*h*2", "IntegrateFrame", lambda s: frame_req(s, depth_msg=depth(data=b"\0" * 99)),
     "INVALID_ARGUMENT", "frame.depth.data"),
    ("frame: 8-bit PNG depth", "IntegrateFrame",
     lambda s: frame_req(s, depth_msg=types_pb2.Image(encoding=E.ENCODING_PNG, data=png8(np.zeros((60, 80), np.uint8)),
                                                      depth_scale=1000)),
     "INVALID_ARGUMENT", "16-bit"),
    ("frame: JPEG depth", "IntegrateFrame", lambda s: frame_req(s, depth_msg=depth(encoding=E.ENCODING_JPEG)),
     "INVALID_ARGUMENT", "frame.depth.encoding"),
    ("frame: 32FC1 bytes wrong", "IntegrateFrame",
     lambda s: frame_req(s, depth_msg=depth(encoding=E.ENCODING_DEPTH_32FC1)), "INVALID_ARGUMENT", "frame.depth.data"),
    ("frame: undecodable colour", "IntegrateFrame",
     lambda s: frame_req(s, color_msg=color(encoding=E.ENCODING_JPEG, data=b"\xff\xd8\xff\xdb\x00\x04ab")),
     "INVALID_ARGUMENT", "frame.color.data"),
    ("frame: no pose (CLIENT)", "IntegrateFrame", lambda s: frame_req(s, pose_msg=None), "INVALID_ARGUMENT",
     "camera_to_world"),
    ("frame: 15 pose values", "IntegrateFrame", lambda s: frame_req(s, pose_msg=pose(np.eye(4).ravel()[:15])),
     "INVALID_ARGUMENT", "camera_to_world.matrix"),
    ("frame: pose scaled x2", "IntegrateFrame", lambda s: frame_req(s, pose_msg=pose(scaled(2.0))),
     "INVALID_ARGUMENT", "not rigid"),
    ("frame: pose reflection", "IntegrateFrame", lambda s: frame_req(s, pose_msg=pose(reflection())),
     "INVALID_ARGUMENT", "det -1"),
    ("frame: pose NaN", "IntegrateFrame", lambda s: frame_req(s, pose_msg=pose(np.where(np.eye(4) == 1, NaN, 0))),
     "INVALID_ARGUMENT", "NaN"),
    ("frame: pose last row", "IntegrateFrame",
     lambda s: frame_req(s, pose_msg=pose(np.vstack([np.eye(4)[:3], [[0, 0, 1, 1]]]))), "INVALID_ARGUMENT",
     "last row"),
    ("frame: bad segment options", "IntegrateFrame",
     lambda s: mapping_pb2.IntegrateFrameRequest(
         **{**_fields(frame_req(s)), "segment_options": segmentation_pb2.SegmentOptions(working_height=2)}),
     "INVALID_ARGUMENT", "segment_options.working_height"),
    # ---- QueryRegion
    ("query: no region", "QueryRegion", lambda s: mapping_pb2.QueryRegionRequest(session_id=s), "INVALID_ARGUMENT",
     "region"),
    ("query: box min > max", "QueryRegion", lambda s: mapping_pb2.QueryRegionRequest(
        session_id=s, box=mapping_pb2.AxisAlignedBox(min=types_pb2.Vector3(x=1, y=1, z=1), max=types_pb2.Vector3())),
     "INVALID_ARGUMENT", "box.max"),
    ("query: sphere radius -1", "QueryRegion", lambda s: mapping_pb2.QueryRegionRequest(
        session_id=s, sphere=mapping_pb2.Sphere(radius=-1)), "INVALID_ARGUMENT", "sphere.radius"),
    ("query: sphere centre NaN", "QueryRegion", lambda s: mapping_pb2.QueryRegionRequest(
        session_id=s, sphere=mapping_pb2.Sphere(center=types_pb2.Vector3(x=NaN), radius=1)), "INVALID_ARGUMENT",
     "sphere.center"),
    ("query: OBB 8 rotation values", "QueryRegion", lambda s: mapping_pb2.QueryRegionRequest(
        session_id=s, oriented_box=mapping_pb2.OrientedBox(extent=types_pb2.Vector3(x=1, y=1, z=1),
                                                           rotation=[1.0] * 8)), "INVALID_ARGUMENT",
     "oriented_box.rotation"),
    ("query: OBB not a rotation", "QueryRegion", lambda s: mapping_pb2.QueryRegionRequest(
        session_id=s, oriented_box=mapping_pb2.OrientedBox(extent=types_pb2.Vector3(x=1, y=1, z=1),
                                                           rotation=[2.0, 0, 0, 0, 1, 0, 0, 0, 1])),
     "INVALID_ARGUMENT", "oriented_box.rotation"),
    ("query: min_confidence 2", "QueryRegion", lambda s: mapping_pb2.QueryRegionRequest(
        session_id=s, point=types_pb2.Vector3(), min_confidence=2), "INVALID_ARGUMENT", "min_confidence"),
    ("query: unknown session", "QueryRegion", lambda s: mapping_pb2.QueryRegionRequest(
        session_id=UNKNOWN_ID, point=types_pb2.Vector3()), "NOT_FOUND", "session_id"),
    # ---- ExportMap / Save / Load / Close
    ("export: chunk 10 bytes", "ExportMap", lambda s: mapping_pb2.ExportMapRequest(session_id=s, chunk_bytes=10),
     "INVALID_ARGUMENT", "chunk_bytes"),
    ("export: format 9", "ExportMap", lambda s: mapping_pb2.ExportMapRequest(session_id=s, format=9),
     "INVALID_ARGUMENT", "format"),
    ("export: unknown session", "ExportMap", lambda s: mapping_pb2.ExportMapRequest(session_id=UNKNOWN_ID),
     "NOT_FOUND", "session_id"),
    ("save: malformed id", "SaveSession", lambda s: mapping_pb2.SaveSessionRequest(session_id="A" * 32),
     "INVALID_ARGUMENT", "session_id"),
    ("load: path traversal", "LoadSession", lambda s: mapping_pb2.LoadSessionRequest(snapshot_id="../../etc/passwd"),
     "INVALID_ARGUMENT", "snapshot_id"),
    ("load: unknown snapshot", "LoadSession", lambda s: mapping_pb2.LoadSessionRequest(snapshot_id=UNKNOWN_ID),
     "NOT_FOUND", "snapshot_id"),
    ("close: unknown session", "CloseSession", lambda s: mapping_pb2.CloseSessionRequest(session_id=UNKNOWN_ID),
     "NOT_FOUND", "session_id"),
]


def _fields(message) -> dict:
    return {field.name: value for field, value in message.ListFields()}


def _call(client, rpc: str, request):
    if rpc in ("Segment", "StreamSegment", "GetModelInfo"):
        method = getattr(client.segmentation, rpc)
    else:
        method = getattr(client.mapping, rpc)
    result = method(request, timeout=10)
    if rpc == "ExportMap":
        result = list(result)
    return result


def map_state(client, sid) -> dict:
    arrays = np.load(io.BytesIO(client.export_map(sid, "voxels_npz")))
    info = [s for s in client.list_sessions() if s.session_id == sid][0]
    return {"arrays": {k: arrays[k].copy() for k in arrays.files}, "stats": info.stats.SerializeToString()}


@pytest.fixture(scope="module")
def mapped_session(running):
    from matmap.client import MatmapClient
    _, port = running
    with MatmapClient(f"127.0.0.1:{port}") as c:
        sid = c.create_session(INTRINSICS, voxel_size_m=0.05)
        rgb, dep = wall_frame(3)
        c.integrate_frame(sid, rgb, dep, camera_to_world=translation())
        c.integrate_frame(sid, rgb, dep, camera_to_world=rotated_x(5))
        before = map_state(c, sid)
        sessions_before = {s.session_id for s in c.list_sessions()}
        yield sid, before, sessions_before


@pytest.mark.parametrize("name,rpc,factory,code,text", CASES, ids=[c[0] for c in CASES])
def test_malformed_request(client, mapped_session, name, rpc, factory, code, text):
    sid = mapped_session[0]
    with pytest.raises(grpc.RpcError) as err:
        _call(client, rpc, factory(sid))
    assert err.value.code().name == code, f"{name}: got {err.value.code().name}: {err.value.details()}"
    assert text in err.value.details(), f"{name}: message {err.value.details()!r} lacks {text!r}"


def test_bad_frame_in_stream_keeps_earlier_frames_and_names_index(client):
    sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
    good = frame_req(sid)
    bad = frame_req(sid, depth_msg=depth(depth_scale=0.0))
    with pytest.raises(grpc.RpcError) as err:
        client.mapping.IntegrateFrames(iter([good, bad, good]), timeout=10)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "frame 1" in err.value.details() and "requests[1].frame.depth.depth_scale" in err.value.details()
    info = [s for s in client.list_sessions() if s.session_id == sid][0]
    assert info.stats.frames_integrated == 1  # the good frame before the bad one
    client.close_session(sid)


def test_after_the_table_server_serves_and_map_is_unchanged(client, mapped_session):
    """Runs after the parametrised table (pytest keeps file order)."""
    sid, before, sessions_before = mapped_session
    after = map_state(client, sid)
    assert after["stats"] == before["stats"]
    assert before["arrays"].keys() == after["arrays"].keys()
    for key in before["arrays"]:
        np.testing.assert_array_equal(after["arrays"][key], before["arrays"][key], err_msg=key)
    assert {s.session_id for s in client.list_sessions()} == sessions_before  # no half-made sessions
    assert client.segment(OK_RGB).labels.shape == (60, 80)
    rgb, dep = wall_frame(3)
    assert client.integrate_frame(sid, rgb, dep, camera_to_world=translation()).integrated
