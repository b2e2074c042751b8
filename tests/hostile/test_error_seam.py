"""One error seam: a client's mistake that the mapper detects is answered with the status the
client can act on (OUT_OF_RANGE / INVALID_ARGUMENT naming the field), never INTERNAL; absurd
regions are answered exactly (clamped to the map's extent, no int64 overflow); the server
stays SERVING and the map unchanged."""
from __future__ import annotations

import grpc
import numpy as np
import pytest

from seam_helpers import INTRINSICS, build_model_dir, info, internal_failures, make_settings, start_server, \
    translation, voxels, wall_frame

from matmap.mapper import errors as mapper_errors
from matmap.mapper.geometry import ROTATION_TOLERANCE
from matmap.v1 import mapping_pb2
from matmap.client import MatmapClient, intrinsics_message
from matmap.service.errors import status_of


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    model_dir = build_model_dir(tmp_path_factory.mktemp("tiny_model"))
    srv, port = start_server(make_settings(model_dir, tmp_path_factory.mktemp("snapshots")))
    assert srv.wait_ready(120), srv.state.load_error
    yield srv, port
    srv.stop()


@pytest.fixture()
def client(server):
    with MatmapClient(f"127.0.0.1:{server[1]}", timeout_s=30) as c:
        yield c


@pytest.fixture()
def mapped(client):
    """A session with one wall frame fused (0.05 m voxels), and its voxels."""
    sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
    rgb, depth = wall_frame(3)
    assert client.integrate_frame(sid, rgb, depth, camera_to_world=translation()).integrated
    yield sid, voxels(client, sid)
    client.close_session(sid)


def assert_healthy_and_unchanged(client, sid, before) -> None:
    assert client.health() == "SERVING"
    after = voxels(client, sid)
    for key in before:
        np.testing.assert_array_equal(after[key], before[key], err_msg=key)


def rotation_with_error(error: float) -> np.ndarray:
    r = np.eye(3)
    r[0, 0] = np.sqrt(1.0 + error)
    return r


def test_a_pose_far_from_the_origin_is_out_of_range_naming_the_field(server, client, mapped):
    sid, before = mapped
    rgb, depth = wall_frame(3)
    with pytest.raises(grpc.RpcError) as err:  # was INTERNAL (a mapper ValueError crossed the seam)
        client.integrate_frame(sid, rgb, depth, camera_to_world=translation(y=2000.0))
    assert err.value.code() == grpc.StatusCode.OUT_OF_RANGE
    assert err.value.details().startswith("camera_to_world.matrix: translation y = 2000 m is beyond the map's extent")
    assert "1638.35 m" in err.value.details()  # 32767 voxels x 0.05 m, the documented bound
    assert_healthy_and_unchanged(client, sid, before)
    assert info(client, sid).stats.frames_received == 1  # refused before admission
    assert internal_failures(server[0]) == 0


def test_a_far_pose_in_a_stream_ends_it_with_out_of_range_and_keeps_earlier_frames(server, client):
    sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
    rgb, depth = wall_frame(1)
    poses = [translation(), translation(x=0.01), translation(z=5000.0), translation()]
    with pytest.raises(grpc.RpcError) as err:
        client.integrate_frames(sid, ((rgb, depth, p) for p in poses))
    assert err.value.code() == grpc.StatusCode.OUT_OF_RANGE
    assert "frame 2" in err.value.details() and "requests[2].camera_to_world.matrix: translation z" \
        in err.value.details() and "2 earlier frames stay integrated" in err.value.details()
    assert info(client, sid).stats.frames_integrated == 2
    assert internal_failures(server[0]) == 0
    client.close_session(sid)


@pytest.mark.parametrize("change,field", [
    (dict(fx=1e-300), "config.intrinsics.fx"),   # accepted at CreateSession before, INTERNAL at the first frame
    (dict(fy=1e300), "config.intrinsics.fy"),
    (dict(fx=1.0), "config.intrinsics.fx"),      # 1 px on an 80 px image: a 176 deg field of view
    (dict(skew=500.0), "config.intrinsics.skew"),
])
def test_absurd_intrinsics_are_refused_at_create_session(server, client, change, field):
    k = dict(INTRINSICS, **change)
    sessions_before = len(client.list_sessions())
    with pytest.raises(grpc.RpcError) as err:
        client.create_session(k)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert err.value.details().startswith(f"{field}: ")
    assert len(client.list_sessions()) == sessions_before and client.health() == "SERVING"
    assert internal_failures(server[0]) == 0


def test_a_camera_that_sees_past_the_map_is_refused_at_create_session(client):
    # 2 mm voxels hold +-65.5 m; a 100 m depth range cannot place a single frame
    with pytest.raises(grpc.RpcError) as err:
        client.create_session(INTRINSICS, voxel_size_m=0.002, max_depth_m=100.0)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert err.value.details().startswith("config.max_depth_m: the camera sees up to")
    assert "+-65.53 m" in err.value.details()


def test_the_service_and_the_mapper_share_one_rotation_tolerance(server, client, mapped):
    """A rotation inside the tolerance works as a pose and as an oriented box (the box was
    INTERNAL: the mapper's own tolerance was 10x tighter); one outside is INVALID_ARGUMENT in
    both places."""
    sid, before = mapped
    inside, outside = rotation_with_error(ROTATION_TOLERANCE / 2), rotation_with_error(ROTATION_TOLERANCE * 3)
    answer = client.query_oriented_box(sid, [0, 0, 1.0], [4, 4, 0.2], inside)
    assert answer.voxel_count == len(before["labels"])
    with pytest.raises(grpc.RpcError) as err:
        client.query_oriented_box(sid, [0, 0, 1.0], [4, 4, 0.2], outside)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert err.value.details().startswith("oriented_box.rotation: not rigid")
    rgb, depth = wall_frame(3)
    pose = translation()
    pose[:3, :3] = outside
    with pytest.raises(grpc.RpcError) as err:
        client.integrate_frame(sid, rgb, depth, camera_to_world=pose)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert err.value.details().startswith("camera_to_world.matrix: not rigid")
    assert_healthy_and_unchanged(client, sid, before)
    assert internal_failures(server[0]) == 0


def test_regions_of_absurd_size_answer_exactly(server, client, mapped):
    """Were OK with 0 voxels (int64 overflow): a box of +-1e18 m and a sphere of radius 1e300
    hold the whole map; a point 1e18 m away holds nothing (it used to hit a voxel)."""
    sid, before = mapped
    n = len(before["labels"])
    assert n > 0
    assert client.query_box(sid, [-1e18] * 3, [1e18] * 3).voxel_count == n
    assert client.query_sphere(sid, [0, 0, 0], 1e300).voxel_count == n
    assert client.query_oriented_box(sid, [0, 0, 0], [1e300] * 3, np.eye(3)).voxel_count == n
    assert client.query_box(sid, [1e18, 1e18, 1e18], [1.7e308] * 3).voxel_count == 0
    assert client.query_point(sid, [1e18, 0.0, 1.0]).voxel_count == 0
    assert client.query_sphere(sid, [1e300, 0, 0], 1.0).voxel_count == 0
    assert_healthy_and_unchanged(client, sid, before)
    assert internal_failures(server[0]) == 0


def test_the_seam_maps_each_mapper_error_once_and_a_plain_value_error_stays_internal():
    cases = [(mapper_errors.OutOfRangeError("beyond", "camera_to_world.matrix"), grpc.StatusCode.OUT_OF_RANGE),
             (mapper_errors.BadGeometryError("not rigid", "p.matrix"), grpc.StatusCode.INVALID_ARGUMENT),
             (mapper_errors.OverBudgetError("too many voxels", "config.max_voxels"),
              grpc.StatusCode.RESOURCE_EXHAUSTED),
             (mapper_errors.SnapshotError("checksum mismatch"), grpc.StatusCode.FAILED_PRECONDITION)]
    for exc, code in cases:
        got, message = status_of(exc)
        assert got == code and message == str(exc)
    assert status_of(ValueError("a bug"))[0] == grpc.StatusCode.INTERNAL


def test_create_session_request_fields_still_named_for_the_old_checks(client):
    request = mapping_pb2.CreateSessionRequest(config=mapping_pb2.SessionConfig(
        intrinsics=intrinsics_message(dict(INTRINSICS, cx=-5.0))))
    with pytest.raises(grpc.RpcError) as err:
        client.mapping.CreateSession(request, timeout=10)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and err.value.details().startswith("config.intrinsics.cx")
