"""Contract v1 extensions (issue 15) against a real server with the tiny model: per-frame
IntegrateStream, google.rpc.Status details, server-side undistortion, GetSession bounds,
explicit empty regions and the model in every response."""
from __future__ import annotations

import io
import sys
from pathlib import Path

import cv2
import grpc
import numpy as np
import pytest
from grpc_status import rpc_status
from google.rpc import error_details_pb2

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "service"))
from svc_helpers import make_settings, start_server  # noqa: E402
from svc_tiny_model import build_model_dir  # noqa: E402

from matmap.client.images import color_image, depth_image  # noqa: E402
from matmap.mapper.classes import MINC_PALETTE  # noqa: E402
from matmap.mapper.undistort import distortion  # noqa: E402
from matmap.v1 import mapping_pb2, mapping_pb2_grpc, segmentation_pb2, segmentation_pb2_grpc, types_pb2  # noqa: E402

W, H = 320, 240
K = dict(width=W, height=H, fx=300.0, fy=300.0, cx=159.5, cy=119.5)
KM = np.array([[K["fx"], 0, K["cx"]], [0, K["fy"], K["cy"]], [0, 0, 1]])


@pytest.fixture(scope="module")
def stubs(tmp_path_factory):
    model = build_model_dir(tmp_path_factory.mktemp("model"))
    server, port = start_server(make_settings(model, tmp_path_factory.mktemp("snap"), working_width=W,
                                              working_height=H, max_sessions=4))
    assert server.wait_ready(30), server.state.load_error
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    yield mapping_pb2_grpc.MappingStub(channel), segmentation_pb2_grpc.SegmentationStub(channel)
    channel.close()
    server.stop()


def _scene(d=None):
    """RGB-D of a tilted wall with vertical stripes of three materials (0.1 m wide), rendered
    exactly per pixel: each pixel's ray (through the distortion d, if any) meets the plane
    Z = 1.2 + 0.4 X + 0.2 Y; no resampling, so only the server's rectification differs."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    if d is None:
        x, y = (u - K["cx"]) / K["fx"], (v - K["cy"]) / K["fy"]
    else:
        pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
        ideal = cv2.undistortPoints(pts, KM, np.asarray(d.coefficients)).reshape(H, W, 2)
        x, y = ideal[..., 0], ideal[..., 1]
    z = 1.2 / (1 - 0.4 * x - 0.2 * y)
    stripe = np.floor(x * z / 0.1).astype(int) % 3
    rgb = np.asarray([MINC_PALETTE[c] for c in (0, 5, 9)], np.uint8)[stripe]
    return rgb, z.astype(np.float32)


def _session(mapping, distortion_msg=None, **config):
    intr = types_pb2.CameraIntrinsics(**K)
    if distortion_msg is not None:
        intr.distortion.CopyFrom(distortion_msg)
    config.setdefault("pose_source", mapping_pb2.POSE_SOURCE_CLIENT)
    cfg = mapping_pb2.SessionConfig(intrinsics=intr, voxel_size_m=0.02, **config)
    return mapping.CreateSession(mapping_pb2.CreateSessionRequest(config=cfg)).session_id


def _request(sid, rgb, depth, x=0.0, sequence=0, depth_scale=1000.0):
    pose = np.eye(4)
    pose[0, 3] = x
    return mapping_pb2.IntegrateFrameRequest(
        session_id=sid, frame=types_pb2.Frame(color=color_image(rgb), sequence=sequence, frame_id="cam_optical",
                                              depth=depth_image(depth.astype(np.float32) if depth.dtype != np.uint16
                                                                else depth, depth_scale=depth_scale)),
        camera_to_world=types_pb2.Pose(matrix=pose.reshape(16).tolist(), frame_id="map"))


def _voxels(mapping, sid):
    data = b"".join(c.data for c in mapping.ExportMap(mapping_pb2.ExportMapRequest(
        session_id=sid, format=mapping_pb2.EXPORT_FORMAT_VOXELS_NPZ)))
    return dict(np.load(io.BytesIO(data)))


def test_stream_answers_every_frame_and_refuses_the_bad_one(stubs):
    """ACCEPTANCE: 5 frames, the 3rd with a bad depth_scale: 4 integrated and answered in order,
    the bad one gets its own INVALID_ARGUMENT with a field violation; the stream goes on."""
    mapping, _ = stubs
    sid = _session(mapping)
    rgb, depth = _scene()
    depth_mm = np.rint(depth * 1000).astype(np.uint16)
    requests = [mapping_pb2.IntegrateStreamRequest(frame=_request(sid, rgb, depth_mm, x=0.01 * i, sequence=i + 1,
                                                                  depth_scale=-1.0 if i == 2 else 1000.0))
                for i in range(5)]
    answers = list(mapping.IntegrateStream(iter(requests), timeout=60))
    assert [a.index for a in answers] == [0, 1, 2, 3, 4] and [a.sequence for a in answers] == [1, 2, 3, 4, 5]
    assert [a.WhichOneof("outcome") for a in answers] == ["result", "result", "error", "result", "result"]
    bad = answers[2].error
    assert bad.code == grpc.StatusCode.INVALID_ARGUMENT.value[0] and bad.code_name == "INVALID_ARGUMENT"
    assert bad.reason == "INVALID_FIELD"
    assert [(v.field, "> 0" in v.description) for v in bad.field_violations] == [("frame.depth.depth_scale", True)]  # the problem, without the path
    for a in (answers[i] for i in (0, 1, 3, 4)):
        r = a.result
        assert r.integrated and r.points_integrated == W * H and r.skip_reason == ""
        assert r.tracking == mapping_pb2.TRACKING_STATE_CLIENT_POSE and r.frame_id == "cam_optical"
        assert len(r.camera_to_world.matrix) == 16 and r.model.id and a.model.sha256 == r.model.sha256
    info = mapping.GetSession(mapping_pb2.GetSessionRequest(session_id=sid)).session
    assert info.stats.frames_integrated == 4 and info.stats.frames_received == 4


def test_stream_refuses_a_pose_in_another_frame_and_goes_on(stubs):
    mapping, _ = stubs
    sid = _session(mapping, world_frame_id="odom")
    rgb, depth = _scene()
    good = _request(sid, rgb, depth)
    good.camera_to_world.frame_id = "odom"
    wrong = _request(sid, rgb, depth)  # frame_id "map"
    answers = list(mapping.IntegrateStream(iter([mapping_pb2.IntegrateStreamRequest(frame=f)
                                                 for f in (wrong, good)]), timeout=60))
    assert answers[0].error.field_violations[0].field == "camera_to_world.frame_id"
    assert answers[1].result.integrated


def test_status_details_field_violation_and_retry_info(stubs):
    mapping, _ = stubs
    sid = _session(mapping)
    rgb, depth = _scene()
    with pytest.raises(grpc.RpcError) as err:
        mapping.IntegrateFrame(_request(sid, rgb, np.rint(depth * 1000).astype(np.uint16), depth_scale=-1.0))
    status = rpc_status.from_call(err.value)
    assert status is not None and status.code == grpc.StatusCode.INVALID_ARGUMENT.value[0]
    found = {}
    for any_detail in status.details:
        for kind in (error_details_pb2.BadRequest, error_details_pb2.ErrorInfo, error_details_pb2.RetryInfo):
            if any_detail.Is(kind.DESCRIPTOR):
                msg = kind()
                any_detail.Unpack(msg)
                found[kind.__name__] = msg
    assert found["BadRequest"].field_violations[0].field == "frame.depth.depth_scale"
    assert found["ErrorInfo"].reason == "INVALID_FIELD" and found["ErrorInfo"].domain == "matmap.dev"
    assert found["ErrorInfo"].metadata["field"] == "frame.depth.depth_scale" and "RetryInfo" not in found
    # RESOURCE_EXHAUSTED (max_sessions=4) carries a RetryInfo
    with pytest.raises(grpc.RpcError) as err:
        for _ in range(5):
            _session(mapping)
    assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    status = rpc_status.from_call(err.value)
    retry = [d for d in status.details if d.Is(error_details_pb2.RetryInfo.DESCRIPTOR)]
    assert len(retry) == 1
    info = error_details_pb2.RetryInfo()
    retry[0].Unpack(info)
    assert info.retry_delay.ToNanoseconds() > 0
    for s in mapping.ListSessions(mapping_pb2.ListSessionsRequest()).sessions:
        mapping.CloseSession(mapping_pb2.CloseSessionRequest(session_id=s.session_id))


@pytest.mark.parametrize("model,coefficients", [
    ("plumb_bob", [-0.12, 0.02, 0.001, -0.0015, 0.0]),
    ("rational_polynomial", [-0.1, 0.01, 0.001, -0.001, 0.0, 0.03, 0.0, 0.0])])
def test_distorted_camera_maps_like_its_rectified_equivalent(stubs, model, coefficients):
    """ACCEPTANCE: images of a plumb_bob camera (known coefficients), undistorted by the server,
    give the voxels of the pinhole images within 1%; without the coefficients they do not."""
    mapping, _ = stubs
    rgb, depth = _scene()
    d = distortion(model, coefficients)
    rgb_d, depth_d = _scene(d)
    msg = types_pb2.Distortion(model={"plumb_bob": types_pb2.DISTORTION_MODEL_PLUMB_BOB,
                                      "rational_polynomial": types_pb2.DISTORTION_MODEL_RATIONAL_POLYNOMIAL}[model],
                               coefficients=coefficients)
    results = {}
    for name, sid, images in (("pinhole", _session(mapping), (rgb, depth)),
                              ("distorted", _session(mapping, msg), (rgb_d, depth_d)),
                              ("ignored", _session(mapping), (rgb_d, depth_d))):
        assert mapping.IntegrateFrame(_request(sid, *images)).integrated
        v = _voxels(mapping, sid)
        results[name] = {tuple(c): int(label) for c, label in zip(v["coords"], v["labels"])}
        mapping.CloseSession(mapping_pb2.CloseSessionRequest(session_id=sid))
    base = results["pinhole"]
    for name, limit in (("distorted", 0.01), ("ignored", None)):
        other = results[name]
        differ = len(set(base) ^ set(other)) / len(set(base) | set(other))
        if limit is None:
            assert differ > 0.05, f"the distortion is too weak to test ({differ:.4f})"
        else:
            assert differ < limit, f"{name}: {differ:.4%} of voxels differ"
            same = sum(base[c] == other[c] for c in set(base) & set(other)) / len(set(base) & set(other))
            assert same > 0.99
    print(f"{model}: distorted vs pinhole: {len(set(base) ^ set(results['distorted']))} of "
          f"{len(set(base) | set(results['distorted']))} voxels differ")


def test_bad_distortion_is_refused_at_create_session(stubs):
    mapping, _ = stubs
    with pytest.raises(grpc.RpcError) as err:
        _session(mapping, types_pb2.Distortion(model=types_pb2.DISTORTION_MODEL_PLUMB_BOB, coefficients=[0.1, 0.2]))
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "config.intrinsics.distortion.coefficients" in err.value.details()
    with pytest.raises(grpc.RpcError) as err:
        _session(mapping, cameras=[mapping_pb2.NamedCamera(name="left", intrinsics=types_pb2.CameraIntrinsics(**K))] * 2)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "config.cameras[1].name" in err.value.details()


def test_named_cameras_share_one_map(stubs):
    """A second camera (half the resolution) of the same session: its frames are checked and
    back-projected with its own intrinsics and land on the default camera's voxels."""
    mapping, _ = stubs
    small = dict(width=W // 2, height=H // 2, fx=K["fx"] / 2, fy=K["fy"] / 2, cx=(K["cx"] + 0.5) / 2 - 0.5,
                 cy=(K["cy"] + 0.5) / 2 - 0.5)
    rgb, depth = _scene()
    rgb_s, depth_s = rgb[::2, ::2].copy(), depth[::2, ::2].copy()  # point-sampled: every other pixel centre
    sid = _session(mapping, cameras=[mapping_pb2.NamedCamera(name="small", frame_id="small_optical",
                                                             intrinsics=types_pb2.CameraIntrinsics(**small))])
    wrong = _request(sid, rgb_s, depth_s)  # no camera named: the default camera's size is expected
    with pytest.raises(grpc.RpcError) as err:
        mapping.IntegrateFrame(wrong)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "frame.depth" in err.value.details()
    request = _request(sid, rgb_s, depth_s)
    request.frame.camera = "small"
    answer = mapping.IntegrateFrame(request)
    assert answer.integrated and answer.points_integrated == (W // 2) * (H // 2) and answer.camera == "small"
    from_small = {tuple(c) for c in _voxels(mapping, sid)["coords"]}
    unknown = _request(sid, rgb_s, depth_s)
    unknown.frame.camera = "nope"
    with pytest.raises(grpc.RpcError) as err:
        mapping.IntegrateFrame(unknown)
    assert "frame.camera" in err.value.details()
    mapping.CloseSession(mapping_pb2.CloseSessionRequest(session_id=sid))
    sid = _session(mapping)
    mapping.IntegrateFrame(_request(sid, rgb, depth))
    from_default = {tuple(c) for c in _voxels(mapping, sid)["coords"]}
    mapping.CloseSession(mapping_pb2.CloseSessionRequest(session_id=sid))
    assert len(from_small & from_default) / len(from_small | from_default) > 0.9
    with pytest.raises(grpc.RpcError) as err:
        _session(mapping, cameras=[mapping_pb2.NamedCamera(name="small", intrinsics=types_pb2.CameraIntrinsics(**small))],
                 pose_source=mapping_pb2.POSE_SOURCE_ODOMETRY)
    assert "config.cameras" in err.value.details()


def test_bounds_contain_every_exported_point_and_empty_regions_say_so(stubs):
    """ACCEPTANCE: GetSession's map bounds contain every exported voxel centre."""
    mapping, segmentation = stubs
    sid = _session(mapping)
    info = mapping.GetSession(mapping_pb2.GetSessionRequest(session_id=sid))
    assert not info.session.stats.HasField("bounds") and info.model.id
    assert info.session.config.world_frame_id == "map"  # the default, said explicitly
    rgb, depth = _scene()
    for i in range(3):
        mapping.IntegrateFrame(_request(sid, rgb, depth, x=0.05 * i))
    info = mapping.GetSession(mapping_pb2.GetSessionRequest(session_id=sid))
    box = info.session.stats.bounds
    lo, hi = np.array([box.min.x, box.min.y, box.min.z]), np.array([box.max.x, box.max.y, box.max.z])
    centers = _voxels(mapping, sid)["centers"]
    assert centers.shape[0] == info.session.stats.voxels > 1000
    assert np.all(centers >= lo) and np.all(centers <= hi)
    assert np.allclose(centers.min(axis=0) - 0.01, lo, atol=1e-5) and np.allclose(centers.max(axis=0) + 0.01, hi, atol=1e-5)
    everything = mapping.QueryRegion(mapping_pb2.QueryRegionRequest(session_id=sid, box=mapping_pb2.AxisAlignedBox(
        min=box.min, max=box.max)))
    assert everything.voxel_count == centers.shape[0] and not everything.empty and everything.model.id
    nothing = mapping.QueryRegion(mapping_pb2.QueryRegionRequest(session_id=sid, sphere=mapping_pb2.Sphere(
        center=types_pb2.Vector3(x=-5, y=-5, z=-5), radius=0.5)))
    assert nothing.voxel_count == 0 and nothing.empty and nothing.dominant_class_name == ""
    seg = segmentation.Segment(segmentation_pb2.SegmentRequest(image=color_image(rgb)))
    assert seg.model.id == info.model.id and seg.model.version
    mapping.CloseSession(mapping_pb2.CloseSessionRequest(session_id=sid))


def test_stream_level_problems_end_it_with_a_status(tmp_path):
    """An idle IntegrateStream ends DEADLINE_EXCEEDED with reason STREAM_IDLE after answering
    the frames it had; it counts as a stream against the per-client stream quota."""
    import queue
    import threading

    model = build_model_dir(tmp_path / "model")
    server, port = start_server(make_settings(model, tmp_path / "snap", working_width=W, working_height=H,
                                              stream_read_timeout_s=1.0, max_streams_per_client=1))
    assert server.wait_ready(60), server.state.load_error
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    mapping = mapping_pb2_grpc.MappingStub(channel)
    try:
        sid = _session(mapping)
        rgb, depth = _scene()
        feed: queue.Queue = queue.Queue()
        feed.put(mapping_pb2.IntegrateStreamRequest(frame=_request(sid, rgb, depth)))
        release = threading.Event()

        def requests():
            yield feed.get()
            release.wait(30)  # then idle: no more messages

        call = mapping.IntegrateStream(requests(), timeout=60)
        first = next(call)
        assert first.result.integrated
        # a second stream of the same client while the first is open: refused by the quota
        with pytest.raises(grpc.RpcError) as err:
            list(mapping.IntegrateStream(iter([]), timeout=10))
        assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        with pytest.raises(grpc.RpcError) as err:
            next(call)
        release.set()
        assert err.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        status = rpc_status.from_call(err.value)
        info = [d for d in status.details if d.Is(error_details_pb2.ErrorInfo.DESCRIPTOR)]
        unpacked = error_details_pb2.ErrorInfo()
        info[0].Unpack(unpacked)
        assert unpacked.reason == "STREAM_IDLE"
    finally:
        channel.close()
        server.stop()


def test_snapshot_keeps_the_camera_contract(stubs):
    """world_frame_id, distortion and named cameras survive SaveSession / LoadSession."""
    mapping, _ = stubs
    msg = types_pb2.Distortion(model=types_pb2.DISTORTION_MODEL_PLUMB_BOB, coefficients=[-0.1, 0.01, 0, 0, 0])
    small = types_pb2.CameraIntrinsics(width=W // 2, height=H // 2, fx=150, fy=150, cx=79.5, cy=59.5)
    sid = _session(mapping, msg, world_frame_id="odom", cameras=[mapping_pb2.NamedCamera(name="small", intrinsics=small)])
    rgb, depth = _scene()
    request = _request(sid, rgb, depth)
    request.camera_to_world.frame_id = "odom"
    assert mapping.IntegrateFrame(request).integrated
    snapshot = mapping.SaveSession(mapping_pb2.SaveSessionRequest(session_id=sid)).snapshot_id
    mapping.CloseSession(mapping_pb2.CloseSessionRequest(session_id=sid))
    loaded = mapping.LoadSession(mapping_pb2.LoadSessionRequest(snapshot_id=snapshot)).session_id
    config = mapping.GetSession(mapping_pb2.GetSessionRequest(session_id=loaded)).session.config
    assert config.world_frame_id == "odom" and list(config.intrinsics.distortion.coefficients) == [-0.1, 0.01, 0, 0, 0]
    assert [c.name for c in config.cameras] == ["small"] and config.cameras[0].intrinsics == small
    mapping.CloseSession(mapping_pb2.CloseSessionRequest(session_id=loaded))


def test_a_stream_of_malformed_frames_is_answered_frame_by_frame(stubs):
    """200 randomly broken frames (sizes, encodings, bytes, scales, poses, ids) in one stream:
    every one is answered, none INTERNAL, and the map is still usable afterwards."""
    mapping, _ = stubs
    sid = _session(mapping)
    rgb, depth = _scene()
    rng = np.random.default_rng(7)
    good = _request(sid, rgb, depth)

    def broken(i):
        r = mapping_pb2.IntegrateFrameRequest()
        r.CopyFrom(good)
        r.frame.sequence = i + 1
        kind = i % 10
        if kind == 0:
            r.frame.depth.data = rng.bytes(int(rng.integers(0, 500)))
        elif kind == 1:
            r.frame.color.encoding = int(rng.integers(0, 20))
        elif kind == 2:
            r.frame.depth.depth_scale = float(rng.choice([0.0, -1.0, np.inf, np.nan, 1e-300]))
        elif kind == 3:
            del r.camera_to_world.matrix[:]
            r.camera_to_world.matrix.extend(rng.normal(size=int(rng.integers(0, 17))).tolist())
        elif kind == 4:
            r.camera_to_world.matrix[3] = float(rng.choice([1e9, np.nan, -1e12]))
        elif kind == 5:
            r.frame.depth.width = int(rng.integers(0, 2000))
        elif kind == 6:
            r.session_id = "".join(rng.choice(list("0123456789abcdefXYZ"), size=int(rng.integers(0, 40))))
        elif kind == 7:
            r.frame.camera = "left"
        elif kind == 8:
            r.frame.color.data = b"\x89PNG\r\n\x1a\n" + rng.bytes(64)
            r.frame.color.encoding = types_pb2.ENCODING_PNG
        else:
            r.frame.ClearField("depth")
        return mapping_pb2.IntegrateStreamRequest(frame=r)

    answers = list(mapping.IntegrateStream(iter([broken(i) for i in range(200)]), timeout=120))
    assert len(answers) == 200 and [a.index for a in answers] == list(range(200))
    codes = {a.error.code_name for a in answers if a.WhichOneof("outcome") == "error"}
    assert "INTERNAL" not in codes and codes <= {"INVALID_ARGUMENT", "OUT_OF_RANGE", "NOT_FOUND"}
    assert sum(a.WhichOneof("outcome") == "error" for a in answers) >= 180
    ok = mapping.IntegrateFrame(_request(sid, rgb, depth))
    assert ok.integrated
    mapping.CloseSession(mapping_pb2.CloseSessionRequest(session_id=sid))


def test_a_refused_stream_ends_at_once_while_the_client_still_sends(tmp_path):
    """max_stream_frames passed: the status comes at once, not after the read timeout, even
    though the client keeps its side of the stream open."""
    import threading
    import time

    model = build_model_dir(tmp_path / "model")
    server, port = start_server(make_settings(model, tmp_path / "snap", working_width=W, working_height=H,
                                              max_stream_frames=2, stream_read_timeout_s=30.0))
    assert server.wait_ready(60), server.state.load_error
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    mapping = mapping_pb2_grpc.MappingStub(channel)
    hold = threading.Event()
    try:
        sid = _session(mapping)
        rgb, depth = _scene()

        def requests():
            for _ in range(3):
                yield mapping_pb2.IntegrateStreamRequest(frame=_request(sid, rgb, depth))
            hold.wait(30)  # keep the stream open

        t0 = time.monotonic()
        call = mapping.IntegrateStream(requests(), timeout=60)
        got = []
        with pytest.raises(grpc.RpcError) as err:
            for answer in call:
                got.append(answer)
        assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and len(got) == 2
        assert time.monotonic() - t0 < 15
    finally:
        hold.set()
        channel.close()
        server.stop()


def test_lockstep_client_gets_each_answer_before_sending_the_next(stubs):
    """A robot that sends a frame and waits for its answer before the next one never stalls
    (the server answers a fused frame without waiting for the next request)."""
    import queue
    import time

    mapping, _ = stubs
    sid = _session(mapping)
    rgb, depth = _scene()
    answered: queue.Queue = queue.Queue()

    def requests():
        for i in range(4):
            if i:
                answered.get(timeout=20)  # the previous frame's answer first
            yield mapping_pb2.IntegrateStreamRequest(frame=_request(sid, rgb, depth, x=0.01 * i, sequence=i + 1))

    t0 = time.monotonic()
    seen = []
    for answer in mapping.IntegrateStream(requests(), timeout=60):
        seen.append(answer.index)
        answered.put(answer.index)
    assert seen == [0, 1, 2, 3] and time.monotonic() - t0 < 15
    mapping.CloseSession(mapping_pb2.CloseSessionRequest(session_id=sid))
