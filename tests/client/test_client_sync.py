"""The blocking client against a real server: values, shapes, error codes, deadlines, sessions."""
from __future__ import annotations

import grpc
import numpy as np
import pytest
from client_helpers import HEIGHT, INTRINSICS, WIDTH, translation

from matmap.client import MatmapClient, MatmapError, depth_image, image_file
from matmap.v1 import types_pb2


def test_segment_labels_probabilities_and_confidence(client, rgb):
    info = client.model_info()
    classes = len(info.classes)
    assert classes > 0 and (info.working_width, info.working_height) == (WIDTH, HEIGHT)
    seg = client.segment(rgb, return_probabilities=True, return_confidence=True)
    assert seg.labels.shape == (HEIGHT, WIDTH) and seg.labels.dtype == np.uint8
    assert int(seg.labels.max()) < classes
    assert seg.probabilities.shape == (classes, HEIGHT, WIDTH)
    np.testing.assert_allclose(seg.probabilities.sum(axis=0), 1.0, atol=1e-3)
    assert seg.confidence.shape == (HEIGHT, WIDTH) and seg.confidence.dtype == np.uint8
    assert seg.class_fractions.shape == (classes,) and abs(float(seg.class_fractions.sum()) - 1.0) < 1e-3


def test_stream_segment_answers_in_order(client, rgb):
    images = [rgb, rgb[::-1].copy(), rgb[:, ::-1].copy()]
    results = list(client.stream_segment(images))
    assert [r.response.sequence for r in results] == [0, 1, 2]
    assert all(r.labels.shape == (HEIGHT, WIDTH) for r in results)


def test_bad_request_is_a_matmap_error_with_code_and_details(client):
    bad = types_pb2.Image(width=WIDTH, height=HEIGHT, encoding=types_pb2.ENCODING_RGB8, data=b"\0" * 10)
    with pytest.raises(MatmapError) as err:
        client.segment(bad)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "image.data" in err.value.details() and err.value.method == "Segment"
    assert isinstance(err.value, grpc.RpcError) and isinstance(err.value.__cause__, grpc.RpcError)
    assert not err.value.retryable


def test_undecodable_file_bytes_are_refused_not_crashed(client):
    with pytest.raises(MatmapError) as err:
        client.segment(image_file(b"\xff\xd8 not really a jpeg", types_pb2.ENCODING_JPEG))
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT


def test_per_call_deadline(client, rgb):
    with pytest.raises(MatmapError) as err:
        client.segment(rgb, timeout_s=1e-4)
    assert err.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED


def test_streams_get_no_deadline_by_default(address, rgb):
    """A client whose unary deadline is far too short for a segmentation still runs a stream."""
    with MatmapClient(address, timeout_s=1e-4) as quick:
        with pytest.raises(MatmapError):
            quick.segment(rgb)
        assert len(list(quick.stream_segment([rgb, rgb]))) == 2


def test_context_manager_closes_the_channel(address):
    with MatmapClient(address) as c:
        assert c.health() == "SERVING"
    with pytest.raises(ValueError):  # grpc: "Cannot invoke RPC on closed channel!"
        c.health()


def test_session_frames_queries_export_and_resume(client, rgb, wall_depth_mm):
    sid = client.create_session(INTRINSICS, voxel_size_m=0.05, max_depth_m=3.0)
    assert len(sid) == 32 and sid in {s.session_id for s in client.list_sessions()}
    first = client.integrate_frame(sid, rgb, wall_depth_mm, camera_to_world=translation(), return_labels=True)
    assert first.integrated and first.points_integrated > 0 and first.voxels_updated > 0
    again = client.integrate_frame(sid, rgb, wall_depth_mm, camera_to_world=translation(), sequence=first.sequence)
    assert again.duplicate and again.stats.frames_integrated == first.stats.frames_integrated
    metres = wall_depth_mm.astype(np.float32) / 1000
    summary = client.integrate_frames(sid, [(rgb, wall_depth_mm, translation(x=0.01)),
                                            (rgb, depth_image(metres), translation(x=0.02))])
    assert summary.frames_received == 2 and summary.frames_integrated == 2
    wall = client.query_box(sid, [-2, -2, 0.9], [2, 2, 1.1])
    assert wall.voxel_count > 0 and not wall.empty
    assert client.query_box(sid, [-2, -2, 2.0], [2, 2, 2.5]).voxel_count == 0  # nothing behind the wall
    ply = client.export_map(sid, "points_ply")
    assert ply.startswith(b"ply\n")
    with pytest.raises(ValueError):
        client.export_map(sid, "obj")
    client.close_session(sid, save=True)
    with pytest.raises(MatmapError) as gone:
        client.query_point(sid, [0, 0, 1])
    assert gone.value.code() == grpc.StatusCode.NOT_FOUND
    resumed = client.call_resuming(sid, client.query_box, [-2, -2, 0.9], [2, 2, 1.1])
    assert resumed.voxel_count == wall.voxel_count
    client.close_session(sid)


def test_call_resuming_passes_other_errors_through(client):
    with pytest.raises(MatmapError) as err:
        client.call_resuming("not-a-session-id!", client.query_point, [0, 0, 0])
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
