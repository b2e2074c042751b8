"""Measured: no single request raises the server's peak RSS by more than its budget.

A `matmap serve` subprocess with the shipped default model; before each request its peak RSS
is reset (/proc/<pid>/clear_refs = 5) and afterwards VmHWM - VmRSS(before) is compared with
the estimate service.budgets makes for that request (which must also be within
max_request_bytes). Requests over a budget are refused and cost (almost) nothing; before the
budgets a 4096x4096 working size peaked at 6.4 GB and a refused return_voxels query at ~1 GB.
Run with -s to see the numbers.
"""
from __future__ import annotations

import grpc
import numpy as np
import pytest

from hostile_helpers import ServerProcess, translation

from matmap.v1 import mapping_pb2, types_pb2
from matmap.service import budgets
from matmap.client import MatmapClient
from matmap.service.config import DEFAULT_MODEL_DIR, Settings

MIB = 1 << 20
REFUSED_MAX = 32 * MIB          # what a refused request may cost: parsing it, a log line
W, H = 640, 480
K = {"width": W, "height": H, "fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5}
CLASSES = 23


def _report(name: str, peak: int, budget: int) -> None:
    print(f"\n[rss] {name}: peak +{peak / MIB:.0f} MiB, budget {budget / MIB:.0f} MiB")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    if not (DEFAULT_MODEL_DIR / "segmenter.onnx").is_file():
        pytest.skip("the shipped default model is missing")
    proc = ServerProcess(DEFAULT_MODEL_DIR, tmp_path_factory.mktemp("rss_snapshots"),
                         env={"MATMAP_MAX_QUERY_VOXELS": "100000", "MATMAP_INTRA_OP_THREADS": "2"})
    yield proc
    proc.stop()


@pytest.fixture(scope="module")
def client(server):
    with MatmapClient(f"127.0.0.1:{server.port}", timeout_s=600) as c:
        c.wait_ready(120)
        yield c


def _scene(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 255, (H, W, 3), np.uint8)
    depth_mm = (1000 + rng.random((H, W)) * 2000).astype(np.uint16)  # noisy: many new voxels per frame
    return rgb, depth_mm


def test_refused_requests_cost_nothing(server, client):
    request = client.segment_request(np.zeros((H, W, 3), np.uint8), working_size=(4096, 4096))
    peak, (code, details) = server.peak_increase(lambda: client.segmentation.Segment(request, timeout=60))
    _report("Segment at a 4096x4096 working size (refused)", peak, REFUSED_MAX)
    assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "max_working_pixels" in details
    assert peak < REFUSED_MAX


def test_segment_at_the_largest_working_size_stays_within_its_estimate(server, client):
    settings = Settings()
    request = client.segment_request(_scene(0)[0], working_size=(1024, 1024))
    estimate = budgets.segment_bytes(settings, CLASSES, request.ByteSize(), W * H, 1024 * 1024)
    peak, (code, _) = server.peak_increase(lambda: client.segmentation.Segment(request, timeout=300))
    _report("Segment 640x480 at 1024x1024 (max_working_pixels)", peak, estimate)
    assert code == grpc.StatusCode.OK
    assert peak <= estimate <= settings.max_request_bytes


@pytest.fixture(scope="module")
def mapped(client):
    """A session with ~0.6 M voxels from three noisy frames (each measured on the way)."""
    sid = client.create_session(K, voxel_size_m=0.02)
    return sid


def test_frames_stay_within_their_estimate(server, client, mapped):
    settings = Settings()
    for i in range(3):
        rgb, depth = _scene(i + 1)
        request = client.frame_request(mapped, rgb, depth, camera_to_world=translation(x=0.5 * i), sequence=i + 1)
        map_bytes = client.list_sessions()[0].stats.bytes
        estimate = budgets.frame_bytes(settings, CLASSES, request.ByteSize(), W * H, W * H, 500 * 500, stride=1,
                                       max_voxels=settings.default_max_voxels, map_bytes=map_bytes,
                                       tsdf=False, odometry=False)
        peak, (code, _) = server.peak_increase(
            lambda: client.mapping.IntegrateFrame(request, metadata=[("x-matmap-session", mapped)], timeout=300))
        _report(f"IntegrateFrame 640x480 #{i + 1}", peak, estimate)
        assert code == grpc.StatusCode.OK and peak <= estimate <= settings.max_request_bytes
    assert client.list_sessions()[0].stats.voxels > 400_000


def _box(lo, hi, **kw):
    return mapping_pb2.QueryRegionRequest(box=mapping_pb2.AxisAlignedBox(
        min=types_pb2.Vector3(x=lo[0], y=lo[1], z=lo[2]), max=types_pb2.Vector3(x=hi[0], y=hi[1], z=hi[2])), **kw)


def test_queries_stay_within_their_estimate(server, client, mapped):
    voxels = client.list_sessions()[0].stats.voxels
    whole = _box((-10, -10, 0), (10, 10, 10), return_voxels=True)
    cap = 100_000
    estimate = budgets.query_bytes(voxels, voxels_returned=cap)
    peak, (code, details) = server.peak_increase(lambda: client.query(mapped, whole))
    _report(f"QueryRegion return_voxels over {voxels} voxels (refused from the count)", peak, estimate)
    assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "max_query_voxels=100000" in details
    assert peak <= budgets.query_bytes(voxels)  # the count pass only: no voxel list was built
    # a region under the cap, with its voxels
    side = 0.3
    while client.query(mapped, _box((-side, -side, 0), (side, side, 4))).voxel_count < 20_000:
        side *= 1.5
    region = _box((-side, -side, 0), (side, side, 4), return_voxels=True)
    count = client.query(mapped, _box((-side, -side, 0), (side, side, 4))).voxel_count
    if count > cap:
        pytest.skip(f"no region of 20 k..100 k voxels found ({count})")
    from matmap.mapper.regions import Box, voxel_bound
    bound = int(min(voxels, voxel_bound(Box([-side, -side, 0], [side, side, 4]), 0.02)))
    estimate = budgets.query_bytes(bound, voxels_returned=min(bound, cap))
    peak, (code, _) = server.peak_increase(lambda: client.query(mapped, region))
    _report(f"QueryRegion return_voxels, {count} voxels listed", peak, estimate)
    assert code == grpc.StatusCode.OK and peak <= estimate


@pytest.mark.parametrize("fmt", ["voxels_npz", "points_ply"])
def test_exports_stay_within_their_estimate(server, client, mapped, fmt):
    voxels = client.list_sessions()[0].stats.voxels
    code_fmt = {"voxels_npz": mapping_pb2.EXPORT_FORMAT_VOXELS_NPZ, "points_ply": mapping_pb2.EXPORT_FORMAT_POINTS_PLY}[fmt]
    _, estimate = budgets.export_bytes(code_fmt, voxels, CLASSES)
    peak, (code, _) = server.peak_increase(lambda: client.export_map(mapped, fmt))
    _report(f"ExportMap {fmt}, {voxels} voxels", peak, estimate)
    assert code == grpc.StatusCode.OK and peak <= estimate <= Settings().max_request_bytes


def test_a_moving_tsdf_session_stays_within_its_reservation(server, client):
    """enable_tsdf with a moving camera: the grid stops at max_tsdf_blocks (refused frames say so);
    growth of the whole process stays within the session's reservation plus one frame."""
    settings = Settings()
    before = server.status()["VmRSS"]
    server.reset_peak()
    sid = client.create_session(K, voxel_size_m=0.01, enable_tsdf=True, max_voxels=500_000)
    rows = np.linspace(1000, 2500, H, dtype=np.float64)[:, None]
    depth = np.broadcast_to(rows, (H, W)).astype(np.uint16)  # a slanted floor, 1 to 2.5 m
    rgb = np.full((H, W, 3), 120, np.uint8)
    codes = []
    for i in range(12):
        code, details = _status(lambda: client.integrate_frame(sid, rgb, depth, camera_to_world=translation(x=1.5 * i)))
        codes.append(code)
        if code != grpc.StatusCode.OK:
            assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "max_tsdf_blocks" in details, details
    growth = server.status()["VmHWM"] - before
    budget = budgets.session_bytes(500_000, tsdf_blocks=settings.max_tsdf_blocks) + budgets.frame_bytes(
        settings, CLASSES, W * H * 5, W * H, W * H, 500 * 500, stride=1, max_voxels=500_000,
        map_bytes=500_000 * budgets.MAP_BYTES_PER_VOXEL, tsdf=True, odometry=False)
    _report(f"12 moving TSDF frames ({codes.count(grpc.StatusCode.OK)} integrated)", growth, budget)
    assert grpc.StatusCode.OK in codes and grpc.StatusCode.RESOURCE_EXHAUSTED in codes
    assert growth <= budget
    client.close_session(sid)


def _status(call):
    try:
        call()
    except grpc.RpcError as exc:
        return exc.code(), exc.details() or ""
    return grpc.StatusCode.OK, ""
