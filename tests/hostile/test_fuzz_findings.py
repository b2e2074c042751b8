"""What the request fuzzer (test_fuzz_requests.py) found, each pinned by a focused test.

1. An `enable_tsdf` session and a frame with no depth pixel in (0, max_depth) (all zero, all
   NaN, all beyond max_depth: a camera facing the sky or a covered lens), or with valid depth
   only between the pixels Open3D samples (every 4th of every 4th row), ended in INTERNAL:
   Open3D raises "No block is touched in TSDF volume" from compute_unique_block_coordinates.
   Such a frame now fuses nothing into the TSDF (the semantic map gets its points as before).
2. ExportMap MESH_PLY of an `enable_tsdf` session with nothing fused yet ended in INTERNAL
   (Open3D: "Input number of keys should > 0" from extract_triangle_mesh): now an empty mesh.
3. A depth_scale that is > 0 but outside float32 (1e-300, 1e300) was accepted: the depth is
   divided in float32, where 1e-300 is 0, so every pixel became inf or NaN (numpy warned; the
   mapper happened to drop them). Now INVALID_ARGUMENT naming frame.depth.depth_scale.
"""
from __future__ import annotations

import grpc
import numpy as np
import pytest

from seam_helpers import INTRINSICS, build_model_dir, internal_failures, make_settings, start_server, \
    translation, wall_frame

from matmap.mapper.geometry import Intrinsics
from matmap.mapper.tsdf import DenseGeometry
from matmap.client import MatmapClient

W, H = INTRINSICS["width"], INTRINSICS["height"]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv, port = start_server(make_settings(build_model_dir(tmp_path_factory.mktemp("tiny_model")),
                                           tmp_path_factory.mktemp("snapshots")))
    assert srv.wait_ready(120), srv.state.load_error
    yield srv, port
    srv.stop()


@pytest.fixture()
def client(server):
    with MatmapClient(f"127.0.0.1:{server[1]}", timeout_s=30) as c:
        yield c


def _ply_counts(data: bytes) -> tuple[int, int]:
    header = data[:data.index(b"end_header")].decode()
    counts = {line.split()[1]: int(line.split()[2]) for line in header.splitlines() if line.startswith("element")}
    return counts["vertex"], counts["face"]


def _sparse() -> np.ndarray:
    """Valid depth only off Open3D's sampling lattice (it reads every 4th pixel of every 4th row):
    the fuzzer's case, uint16 noise at depth_scale 1 (metres), where a few pixels are 1..3 m."""
    depth = np.zeros((H, W), np.uint16)
    depth[1::4, 2::4] = 1500
    return depth


NO_DEPTH = {
    "zeros": np.zeros((H, W), np.uint16),
    "beyond max_depth": np.full((H, W), 65535, np.uint16),          # 65.5 m, max_depth_m 4
    "nan metres": np.full((H, W), np.nan, np.float32),
    "negative metres": np.full((H, W), -1.0, np.float32),
    "sparse": _sparse(),
}


@pytest.mark.parametrize("name", list(NO_DEPTH))
def test_a_tsdf_frame_without_valid_depth_is_answered_and_fuses_nothing(server, client, name):
    sid = client.create_session(INTRINSICS, voxel_size_m=0.05, enable_tsdf=True)
    rgb, depth = wall_frame(3)
    for x in (0.0, 0.05, 0.1, 0.15):  # into an empty grid, then between real frames
        answer = client.integrate_frame(sid, rgb, NO_DEPTH[name], camera_to_world=translation(x=x))  # was INTERNAL
        assert answer.integrated and answer.points_integrated == (300 if name == "sparse" else 0)
        client.integrate_frame(sid, rgb, depth, camera_to_world=translation(x=x))
    session = server[0].state.sessions.get(sid, "anonymous")
    assert session.tsdf.frames == 4  # the real frames only
    vertices, faces = _ply_counts(client.export_map(sid, "mesh_ply"))  # (a mesh needs > 3 observations)
    assert vertices > 0 and faces > 0
    assert client.health() == "SERVING" and internal_failures(server[0]) == 0
    client.close_session(sid)


def test_the_mesh_of_a_tsdf_session_with_nothing_fused_is_empty(server, client):
    sid = client.create_session(INTRINSICS, voxel_size_m=0.05, enable_tsdf=True)
    assert _ply_counts(client.export_map(sid, "mesh_ply")) == (0, 0)  # was INTERNAL
    rgb, _ = wall_frame(3)
    client.integrate_frame(sid, rgb, NO_DEPTH["zeros"], camera_to_world=translation())
    assert _ply_counts(client.export_map(sid, "mesh_ply")) == (0, 0)
    assert internal_failures(server[0]) == 0
    client.close_session(sid)


def test_a_frame_touching_no_block_is_not_refused_by_the_tsdf_budget(tmp_path):
    """The TSDF budget is about growth: a frame that touches no block passes it (and never reads
    the blocks it would touch), even on a server whose max_tsdf_blocks is below the grid's
    initial capacity of 256 blocks, where the capacity check refuses real frames."""
    model_dir = build_model_dir(tmp_path / "model")
    srv, port = start_server(make_settings(model_dir, tmp_path / "snapshots", max_tsdf_blocks=16))
    try:
        assert srv.wait_ready(120), srv.state.load_error
        with MatmapClient(f"127.0.0.1:{port}", timeout_s=30) as client:
            sid = client.create_session(INTRINSICS, voxel_size_m=0.05, enable_tsdf=True)
            rgb, depth = wall_frame(3)
            assert client.integrate_frame(sid, rgb, NO_DEPTH["zeros"], camera_to_world=translation()).integrated
            try:
                client.integrate_frame(sid, rgb, depth, camera_to_world=translation())
            except grpc.RpcError as exc:
                assert exc.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "max_tsdf_blocks=16" in exc.details()
        assert internal_failures(srv) == 0
    finally:
        srv.stop()


def test_dense_geometry_plans_no_blocks_for_a_frame_without_valid_depth():
    k = Intrinsics(W, H, 70.0, 70.0, 39.5, 29.5)
    grid = DenseGeometry(0.05, initial_blocks=64, max_depth=4.0)
    rgb = np.zeros((H, W, 3), np.uint8)
    for depth in (np.zeros((H, W), np.float32), np.full((H, W), 4.0, np.float32), np.full((H, W), np.nan, np.float32),
                  _sparse().astype(np.float32) / 1000):
        plan = grid.plan(depth, k, np.eye(4))
        assert plan.coords is None and plan.new_blocks == 0
        grid.integrate(depth, rgb, k, np.eye(4), plan=plan)
        assert grid.blocks == 0 and grid.frames == 0
    vertices, triangles, colors, labels = grid.triangle_mesh()
    assert vertices.shape == (0, 3) and triangles.shape == (0, 3) and colors.shape == (0, 3) and labels.shape == (0,)
    just_inside = np.full((H, W), 3.99, np.float32)  # a pixel inside max_depth still touches blocks
    plan = grid.plan(just_inside, k, np.eye(4))
    assert plan.coords is not None and plan.new_blocks > 0
    grid.integrate(just_inside, rgb, k, np.eye(4), plan=plan)
    assert grid.blocks == plan.new_blocks and grid.frames == 1


@pytest.mark.parametrize("scale", [1e-300, 5e-324, 1e300, 1.7976931348623157e308])
def test_a_depth_scale_outside_float32_is_refused_naming_the_field(server, client, scale):
    sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
    rgb, depth = wall_frame(3)
    with pytest.raises(grpc.RpcError) as err:
        client.integrate_frame(sid, rgb, depth, camera_to_world=translation(), depth_scale=scale)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert err.value.details().startswith("frame.depth.depth_scale: ") and "float32" in err.value.details()
    # an odd scale float32 holds is still a depth: 1000 raw / 1e-3 = 1e6 m, beyond max_depth_m
    answer = client.integrate_frame(sid, rgb, depth, camera_to_world=translation(), depth_scale=1e-3)
    assert answer.points_integrated == 0
    assert internal_failures(server[0]) == 0
    client.close_session(sid)
