"""Every RPC of the v1 contract through a real server on a loopback port (tiny model)."""
from __future__ import annotations

import io

import grpc
import numpy as np
import pytest

from svc_fixtures import client, running, tiny_model_dir  # noqa: F401 (fixtures)
from svc_helpers import HEIGHT, INTRINSICS, WIDTH, translation, wall_frame
from svc_tiny_model import palette_image

from matmap.mapper.classes import MINC_CLASSES, MINC_PALETTE
from matmap.v1 import mapping_pb2, segmentation_pb2, types_pb2
from matmap.service import frames

BRICK, WOOD, METAL = MINC_CLASSES.index("brick"), MINC_CLASSES.index("wood"), MINC_CLASSES.index("metal")


def two_material_image(height: int = 90, width: int = 120) -> np.ndarray:
    return np.concatenate([palette_image(BRICK, height, width // 2), palette_image(WOOD, height, width // 2)], axis=1)


def test_model_info(client):
    info = client.model_info()
    assert list(info.classes) == list(MINC_CLASSES)
    assert [(c.r, c.g, c.b) for c in info.palette] == [tuple(p) for p in MINC_PALETTE]
    assert info.crf_iterations == 5 and info.arch.startswith("tiny")
    assert (info.working_width, info.working_height) == (64, 48)
    assert len(info.model_sha256) == 64 and info.onnxruntime_version and info.max_pixels > 0


@pytest.mark.parametrize("encoding", [types_pb2.ENCODING_RGB8, types_pb2.ENCODING_BGR8, types_pb2.ENCODING_PNG])
def test_segment_labels_at_input_size(client, encoding):
    image = two_material_image()
    result = client.segment(image, encoding=encoding)
    assert result.labels.shape == (90, 120) and result.labels.dtype == np.uint8
    # Nearest resampling through the 64x48 working size: columns far from the seam are exact.
    assert np.all(result.labels[:, :50] == BRICK) and np.all(result.labels[:, 70:] == WOOD)
    fractions = result.class_fractions
    assert fractions.shape == (23,) and abs(fractions.sum() - 1) < 1e-5
    assert 0.4 < fractions[BRICK] < 0.6 and 0.4 < fractions[WOOD] < 0.6


def test_segment_jpeg_probabilities_confidence_png_labels(client):
    image = two_material_image()
    result = client.segment(image, encoding=types_pb2.ENCODING_JPEG, return_probabilities=True, return_confidence=True,
                            label_encoding=types_pb2.ENCODING_PNG)
    assert result.response.labels.encoding == types_pb2.ENCODING_PNG
    assert np.all(result.labels[:, :50] == BRICK)
    probs = result.probabilities
    assert probs.shape == (23, 48, 64)  # working size
    np.testing.assert_allclose(probs.sum(axis=0), 1.0, atol=1e-4)
    assert result.confidence.shape == (90, 120) and result.confidence.min() > 150


def test_segment_working_size_and_disable_crf(client):
    image = two_material_image()
    crf = client.segment(image, return_probabilities=True, working_size=(32, 24))
    fcn = client.segment(image, return_probabilities=True, working_size=(32, 24), with_crf=False)
    assert crf.probabilities.shape == (23, 24, 32)
    # fcn.onnx of the fixture is the softer model: same labels, lower peak probability.
    assert np.array_equal(crf.labels, fcn.labels)
    assert fcn.probabilities.max() < crf.probabilities.max() - 0.2


def test_segment_echoes_and_times(client):
    request = client.segment_request(two_material_image(), sequence=7, timestamp_ns=123456789)
    response = client.segmentation.Segment(request, timeout=10)
    assert response.sequence == 7 and response.timestamp_ns == 123456789
    assert response.timings.inference_ms > 0 and response.timings.total_ms >= response.timings.inference_ms


def test_stream_segment_in_order(client):
    classes = [BRICK, WOOD, METAL, BRICK, WOOD, METAL, BRICK, WOOD]
    images = [palette_image(c, 40, 50) for c in classes]
    results = list(client.stream_segment(images))
    assert [int(r.response.sequence) for r in results] == list(range(len(classes)))
    assert [int(np.bincount(r.labels.ravel()).argmax()) for r in results] == classes


def test_mapping_session_end_to_end(client, tmp_path):
    sid = client.create_session(INTRINSICS, voxel_size_m=0.05, name="e2e")
    assert len(sid) == 32 and int(sid, 16) >= 0
    assert sid in [s.session_id for s in client.list_sessions()]
    rgb, depth = wall_frame(BRICK, depth_m=1.0)
    first = client.integrate_frame(sid, rgb, depth, camera_to_world=translation(), return_labels=True,
                                   sequence=3, timestamp_ns=42)
    assert first.integrated and first.tracking == mapping_pb2.TRACKING_STATE_CLIENT_POSE
    assert first.points_integrated == WIDTH * HEIGHT and first.voxels_updated > 0
    assert first.sequence == 3 and first.timestamp_ns == 42
    assert np.all(frames.decode_labels(first.labels) == BRICK)
    np.testing.assert_allclose(np.asarray(first.camera_to_world.matrix).reshape(4, 4), translation())
    assert first.timings.integration_ms > 0 and first.stats.frames_integrated == 1
    # Streamed frames from a camera 5 cm to the side.
    summary = client.integrate_frames(sid, [(rgb, depth, translation(x=0.05))] * 3)
    assert summary.frames_received == 3 and summary.frames_integrated == 3
    assert summary.responses[-1].stats.frames_integrated == 4

    # Queries: the wall is at z = 1 m, brick, confident.
    box = client.query_box(sid, [-2, -2, 0.9], [2, 2, 1.1])
    assert box.voxel_count == first.stats.voxels or box.voxel_count > 0
    assert box.dominant_class_name == "brick" and box.dominant_confidence > 0.8
    assert box.classes[0].class_name == "brick" and box.classes[0].volume_m3 > 0
    empty = client.query_box(sid, [-2, -2, 2.0], [2, 2, 3.0])
    assert empty.voxel_count == 0 and empty.dominant_class_name == ""
    sphere = client.query_sphere(sid, [0, 0, 1.0], 0.2, return_voxels=True)
    assert sphere.voxel_count == len(sphere.voxels) > 0
    assert all(v.label == BRICK and 0 < v.confidence <= 1 and v.observations >= 1 for v in sphere.voxels)
    point = client.query_point(sid, [0.01, 0.01, 1.01])
    assert point.voxel_count == 1 and point.dominant_class_name == "brick"
    obb = client.query_oriented_box(sid, [0, 0, 1.0], [0.5, 0.5, 0.2], np.eye(3), min_observations=2)
    assert 0 < obb.voxel_count <= box.voxel_count

    # Exports: PLY points, raw voxels; chunked with offsets.
    ply = client.export_map(sid, "points_ply", chunk_bytes=4096, path=tmp_path / "map.ply")
    assert ply.startswith(b"ply") and (tmp_path / "map.ply").read_bytes() == ply
    npz = np.load(io.BytesIO(client.export_map(sid, "voxels_npz")))
    assert npz["labels"].shape[0] == npz["log_probs"].shape[0] == npz["coords"].shape[0]
    assert npz["log_probs"].shape[1] == 23 and set(np.unique(npz["labels"])) == {BRICK}
    assert list(npz["classes"]) == list(MINC_CLASSES)
    with pytest.raises(grpc.RpcError) as err:
        client.export_map(sid, "mesh_ply")
    assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION

    # Save, load as a new session with the same content, close with save.
    saved = client.save_session(sid)
    assert len(saved.snapshot_id) == 32 and saved.bytes > 0 and len(saved.sha256) == 64
    loaded = client.load_session(saved.snapshot_id)
    assert loaded != sid
    again = client.query_box(loaded, [-2, -2, 0.9], [2, 2, 1.1])
    assert again.voxel_count == box.voxel_count and again.dominant_class_name == "brick"
    assert abs(again.dominant_confidence - box.dominant_confidence) < 1e-6
    snapshot = client.close_session(sid, save=True)
    assert len(snapshot) == 32
    assert client.close_session(loaded) == ""
    remaining = {s.session_id for s in client.list_sessions()}
    assert sid not in remaining and loaded not in remaining
    with pytest.raises(grpc.RpcError) as err:
        client.query_box(sid, [0, 0, 0], [1, 1, 1])
    assert err.value.code() == grpc.StatusCode.NOT_FOUND


def test_bayesian_update_through_the_service(client):
    """Evidence accumulates: brick twice then wood once leaves brick dominant but less sure."""
    sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
    brick, depth = wall_frame(BRICK)
    wood, _ = wall_frame(WOOD)
    client.integrate_frame(sid, brick, depth, camera_to_world=translation())
    client.integrate_frame(sid, brick, depth, camera_to_world=translation())
    sure = client.query_box(sid, [-2, -2, 0.9], [2, 2, 1.1]).dominant_confidence
    client.integrate_frame(sid, wood, depth, camera_to_world=translation())
    after = client.query_box(sid, [-2, -2, 0.9], [2, 2, 1.1])
    assert after.dominant_class_name == "brick" and after.dominant_confidence < sure
    client.integrate_frame(sid, wood, depth, camera_to_world=translation())
    client.integrate_frame(sid, wood, depth, camera_to_world=translation())
    assert client.query_box(sid, [-2, -2, 0.9], [2, 2, 1.1]).dominant_class_name == "wood"
    client.close_session(sid)


def test_keyframes_only_skips_small_motion(client):
    sid = client.create_session(INTRINSICS, keyframes_only=True)
    rgb, depth = wall_frame(METAL)
    results = [client.integrate_frame(sid, rgb, depth, camera_to_world=translation(x=x)).integrated
               for x in (0.0, 0.01, 0.02, 0.15)]
    assert results == [True, False, False, True]
    info = [s for s in client.list_sessions() if s.session_id == sid][0]
    assert info.stats.frames_received == 4 and info.stats.frames_integrated == 2
    client.close_session(sid)


def test_depth_encodings_agree(client):
    """16UC1 mm, 32FC1 m and 16-bit PNG of the same depth give the same map."""
    rgb, depth_mm = wall_frame(WOOD, depth_m=1.2)
    answers = []
    for encoding, depth in ((types_pb2.ENCODING_DEPTH_16UC1, depth_mm), (types_pb2.ENCODING_DEPTH_32FC1, depth_mm / 1000.0),
                            (types_pb2.ENCODING_PNG, depth_mm)):
        sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
        depth_msg = frames.depth_image(np.asarray(depth, np.float32 if encoding == types_pb2.ENCODING_DEPTH_32FC1 else np.uint16),
                                       encoding, 1000.0)
        client.integrate_frame(sid, rgb, depth_msg, camera_to_world=translation())
        answer = client.query_box(sid, [-2, -2, 1.0], [2, 2, 1.4])
        answers.append((answer.voxel_count, answer.dominant_class_name))
        client.close_session(sid)
    assert answers[0] == answers[1] == answers[2] and answers[0][0] > 0 and answers[0][1] == "wood"


def test_session_header_must_match(client):
    sid = client.create_session(INTRINSICS)
    request = mapping_pb2.QueryRegionRequest(session_id=sid, point=types_pb2.Vector3(x=0, y=0, z=1))
    with pytest.raises(grpc.RpcError) as err:
        client.mapping.QueryRegion(request, metadata=[("x-matmap-session", "0" * 32)], timeout=5)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "x-matmap-session" in err.value.details()
    client.close_session(sid)


def test_requested_session_id_collision(client):
    sid = client.create_session(INTRINSICS)
    with pytest.raises(grpc.RpcError) as err:
        client.create_session(INTRINSICS, session_id=sid)
    assert err.value.code() == grpc.StatusCode.ALREADY_EXISTS
    client.close_session(sid)


def test_stream_segment_reports_bad_message_index(client):
    good = client.segment_request(palette_image(BRICK, 20, 20))
    bad = segmentation_pb2.SegmentRequest(image=types_pb2.Image(width=20, height=20, encoding=types_pb2.ENCODING_RGB8,
                                                                data=b"\0" * 10))
    with pytest.raises(grpc.RpcError) as err:
        list(client.segmentation.StreamSegment(iter([good, bad]), timeout=10))
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "message 1" in err.value.details() and "requests[1].image.data" in err.value.details()


def test_odometry_session_tracks_synthetic_frames(client):
    """pose_source ODOMETRY: the server tracks the camera (mapper.odometry) from RGB-D alone."""
    synthetic = pytest.importorskip("matmap.devkit.synthetic")
    from matmap.mapper.geometry import Intrinsics

    intrinsics = Intrinsics(160, 120, 140.0, 140.0, 79.5, 59.5)
    scene = synthetic.make_scene(seed=0)
    poses = synthetic.orbit_poses(40)[:3]
    sid = client.create_session(intrinsics, pose_source="odometry", voxel_size_m=0.05)
    responses = []
    for pose in poses:
        frame = scene.render(pose, intrinsics)
        depth_mm = np.clip(np.rint(frame.depth_m * 1000), 0, 65535).astype(np.uint16)
        responses.append(client.integrate_frame(sid, frame.rgb, depth_mm))
    assert all(r.tracking == mapping_pb2.TRACKING_STATE_OK for r in responses)
    assert all(r.integrated for r in responses[:1])
    first = np.asarray(responses[0].camera_to_world.matrix).reshape(4, 4)
    np.testing.assert_allclose(first, np.eye(4), atol=1e-9)  # odometry starts at the identity
    # Relative motion estimated by the server matches the true relative motion.
    true_rel = np.linalg.inv(poses[0]) @ poses[2]
    est_rel = np.asarray(responses[2].camera_to_world.matrix).reshape(4, 4)
    assert np.linalg.norm(est_rel[:3, 3] - true_rel[:3, 3]) < 0.03
    client.close_session(sid)


def test_odometry_refuses_skewed_intrinsics(client):
    with pytest.raises(grpc.RpcError) as err:
        client.create_session({**INTRINSICS, "skew": 0.5}, pose_source="odometry")
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "config.intrinsics.skew" in err.value.details()


def test_tsdf_session_exports_a_material_mesh(client, tmp_path):
    """enable_tsdf: ExportMap MESH_PLY streams a TSDF mesh coloured by material (mapper.tsdf)."""
    synthetic = pytest.importorskip("matmap.devkit.synthetic")
    from matmap.mapper.geometry import Intrinsics

    intrinsics = Intrinsics(160, 120, 140.0, 140.0, 79.5, 59.5)
    scene = synthetic.make_scene(seed=0)
    sid = client.create_session(intrinsics, voxel_size_m=0.04, enable_tsdf=True)
    for pose in synthetic.orbit_poses(4):
        frame = scene.render(pose, intrinsics)
        depth_mm = np.clip(np.rint(frame.depth_m * 1000), 0, 65535).astype(np.uint16)
        assert client.integrate_frame(sid, frame.rgb, depth_mm, camera_to_world=pose).integrated
    mesh = client.export_map(sid, "mesh_ply", chunk_bytes=64 * 1024, path=tmp_path / "mesh.ply")
    header = mesh[:mesh.index(b"end_header")].decode()
    faces = int(next(line.split()[-1] for line in header.splitlines() if line.startswith("element face")))
    assert mesh.startswith(b"ply") and faces > 100
    import open3d as o3d
    loaded = o3d.io.read_triangle_mesh(str(tmp_path / "mesh.ply"))
    assert len(loaded.triangles) == faces
    client.close_session(sid)


def test_stream_window_keeps_frame_order_and_the_same_map(tiny_model_dir, tmp_path):
    """IntegrateFrames segments up to stream_window frames at once but fuses them in order:
    the map equals that of the same frames sent one by one with IntegrateFrame."""
    from svc_helpers import make_settings, start_server
    from matmap.client import MatmapClient
    materials = [BRICK, WOOD, METAL, WOOD, BRICK, METAL, BRICK]
    frames_in = [(*wall_frame(m, depth_m=1.0 + 0.02 * i), translation(x=0.01 * i)) for i, m in enumerate(materials)]
    server, port = start_server(make_settings(tiny_model_dir, tmp_path, stream_window=3, intra_op_threads=3))
    try:
        assert server.wait_ready(30), server.state.load_error
        assert server.state.engine.stream_threads == 1 and server.state.engine.threads == 3
        with MatmapClient(f"127.0.0.1:{port}", timeout_s=60) as c:
            streamed, unary = (c.create_session(INTRINSICS, voxel_size_m=0.05) for _ in range(2))
            summary = c.integrate_frames(streamed, frames_in)
            for rgb, depth, pose in frames_in:
                c.integrate_frame(unary, rgb, depth, camera_to_world=pose)
            assert summary.frames_received == summary.frames_integrated == len(materials)
            sequences = [r.sequence for r in summary.responses]  # the client's, echoed in order
            assert sequences[0] > 0 and all(a < b for a, b in zip(sequences, sequences[1:]))
            assert [np.asarray(r.camera_to_world.matrix)[3] for r in summary.responses] == \
                [pytest.approx(0.01 * i) for i in range(len(materials))]
            a = np.load(io.BytesIO(c.export_map(streamed, "voxels_npz")))
            b = np.load(io.BytesIO(c.export_map(unary, "voxels_npz")))
            assert a.files == b.files and len(a[a.files[0]]) > 0
            for key in a.files:
                np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    finally:
        server.stop()
