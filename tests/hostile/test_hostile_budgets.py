"""Every resource has a budget, checked before the work is done (issue 13, part A).

Defects reproduced: a 4096x4096 working size was accepted (27 s, 6.4 GB); a return_voxels
query built ~1 GB before its 500 k cap refused it; QueryRegion took no admission slot; a
TSDF session with a moving camera grew without bound; a VOXELS_NPZ export held the session
lock for seconds; nothing priced a call or a session against the process's memory.
Each test asserts the status and the limit named, that no work was done, that the server stays
SERVING, and that accepted data stays.
"""
from __future__ import annotations

import io
import threading

import grpc
import numpy as np
import pytest

from hostile_helpers import (INTRINSICS, health, palette_image, server_factory, status_of, tiny_model_dir,
                             translation, wait_for, wall_frame)  # noqa: F401 (fixtures)

from matmap.v1 import mapping_pb2, segmentation_pb2, types_pb2
from matmap.service import budgets, exports
from matmap.client import MatmapClient
from matmap.service.inference import SegmenterEngine

BRICK = 1
RE = grpc.StatusCode.RESOURCE_EXHAUSTED


class CountingEngine(SegmenterEngine):
    """The tiny model, counting segmentations (a refused call must not reach the engine)."""

    calls = 0

    def segment(self, rgb, **kw):
        CountingEngine.calls += 1
        return super().segment(rgb, **kw)


def counting_factory(settings):
    CountingEngine.calls = 0
    return CountingEngine(settings.model_dir, threads=1)


def _owned(server, sid: str):
    return server.state.sessions.get(sid, "anonymous")


def test_working_size_over_the_pixel_budget_is_refused_before_any_work(server_factory):
    server, port = server_factory(engine_factory=counting_factory)
    with MatmapClient(f"127.0.0.1:{port}") as client:
        warm = CountingEngine.calls
        code, details = status_of(lambda: client.segment(palette_image(BRICK, 20, 20), working_size=(4096, 4096)))
        assert code == RE and "max_working_pixels" in details and "4096x4096" in details, details
        sid = client.create_session(INTRINSICS)
        rgb, depth = wall_frame(BRICK)
        big = segmentation_pb2.SegmentOptions(working_width=2048, working_height=2048)
        code, details = status_of(lambda: client.integrate_frame(sid, rgb, depth, camera_to_world=translation(),
                                                                 segment_options=big))
        assert code == RE and "segment_options" in details and "max_working_pixels" in details, details
        requests = [client.segment_request(palette_image(BRICK, 20, 20)),
                    client.segment_request(palette_image(BRICK, 20, 20), working_size=(4096, 4096))]
        code, details = status_of(lambda: list(client.segmentation.StreamSegment(iter(requests), timeout=20)))
        assert code == RE and "requests[1].options" in details, details
        assert CountingEngine.calls == warm + 1  # only the good stream message was segmented
        assert client.list_sessions()[0].stats.voxels == 0  # the refused frame changed nothing
        # the limit is the budget, not the field range: within it the same call works
        assert client.segment(palette_image(BRICK, 20, 20), working_size=(1024, 1024)).labels.shape == (20, 20)
    assert health(port) == "SERVING"


def test_a_call_over_max_request_bytes_is_refused_before_decoding(server_factory):
    server, port = server_factory(engine_factory=counting_factory, max_request_bytes=64 << 20)
    with MatmapClient(f"127.0.0.1:{port}") as client:
        warm = CountingEngine.calls
        image = palette_image(BRICK, 2600, 2600)  # 20 MB raw: ~90 MB decoded, resized, labelled
        code, details = status_of(lambda: client.segment(image))
        assert code == RE and "max_request_bytes" in details and "MATMAP_MAX_REQUEST_BYTES" in details, details
        assert CountingEngine.calls == warm
        assert client.segment(palette_image(BRICK, 200, 200)).labels.shape == (200, 200)
    assert health(port) == "SERVING"


@pytest.fixture()
def fine_map(server_factory):
    """A server with a 1 cm map of a brick wall (~4800 voxels)."""
    server, port = server_factory(max_query_voxels=100, max_export_bytes=64 << 10)
    client = MatmapClient(f"127.0.0.1:{port}")
    sid = client.create_session(INTRINSICS, voxel_size_m=0.01)
    rgb, depth = wall_frame(BRICK)
    client.integrate_frame(sid, rgb, depth, camera_to_world=translation())
    yield server, port, client, sid
    client.close()


def test_a_voxel_list_over_the_cap_is_counted_before_it_is_built(fine_map, monkeypatch):
    server, port, client, sid = fine_map
    from matmap.mapper.voxel_map import SemanticVoxelMap
    built = []
    original = SemanticVoxelMap.voxel_arrays
    monkeypatch.setattr(SemanticVoxelMap, "voxel_arrays",
                        lambda self, index=None: built.append(index) or original(self, index))
    total = client.query_box(sid, [-5, -5, 0], [5, 5, 5]).voxel_count
    assert total > 1000
    code, details = status_of(lambda: client.query_box(sid, [-5, -5, 0], [5, 5, 5], return_voxels=True))
    assert code == RE and "max_query_voxels=100" in details and str(total) in details, details
    assert built == []  # refused from the count: no voxel was materialised
    small = client.query_sphere(sid, [0.0, 0.0, 1.005], 0.02, return_voxels=True)
    assert 0 < small.voxel_count <= 100 and len(small.voxels) == small.voxel_count
    assert client.query_box(sid, [-5, -5, 0], [5, 5, 5]).voxel_count == total  # the map is intact
    assert health(port) == "SERVING"


def test_queries_take_a_map_slot_of_their_own(server_factory):
    server, port = server_factory(max_concurrent_map_requests=1, max_map_queue=0)
    with MatmapClient(f"127.0.0.1:{port}") as client, MatmapClient(f"127.0.0.1:{port}") as other:
        sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
        rgb, depth = wall_frame(BRICK)
        client.integrate_frame(sid, rgb, depth, camera_to_world=translation())
        session = _owned(server, sid)
        answers = []
        with session.lock:  # a frame being fused: the first query holds the map slot and waits
            thread = threading.Thread(target=lambda: answers.append(client.query_point(sid, [0.0, 0.0, 1.01])))
            thread.start()
            wait_for(lambda: server.map_limiter.running == 1, "the first query to hold the map slot")
            code, details = status_of(lambda: other.query_point(sid, [0.0, 0.0, 1.01]))
            assert code == RE and "max_concurrent_map_requests=1" in details, details
            assert health(port) == "SERVING"  # health and inference do not queue behind map calls
            assert other.segment(palette_image(BRICK, 16, 16)).labels.shape == (16, 16)
        thread.join(20)
        assert answers and answers[0].voxel_count == 1 and answers[0].dominant_class == BRICK


def test_an_export_over_max_export_bytes_is_refused(fine_map):
    server, port, client, sid = fine_map
    code, details = status_of(lambda: client.export_map(sid, "points_ply"))
    assert code == RE and "max_export_bytes" in details, details
    assert client.query_box(sid, [-5, -5, 0], [5, 5, 5]).voxel_count > 1000
    assert health(port) == "SERVING"


def test_npz_export_is_encoded_outside_the_session_lock(server_factory, monkeypatch):
    server, port = server_factory()
    entered, proceed = threading.Event(), threading.Event()
    encode = exports.voxels_npz

    def slow_encode(voxel_map):
        entered.set()
        assert proceed.wait(30)
        return encode(voxel_map)

    monkeypatch.setattr(exports, "voxels_npz", slow_encode)
    with MatmapClient(f"127.0.0.1:{port}") as client:
        sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
        rgb, depth = wall_frame(BRICK)
        client.integrate_frame(sid, rgb, depth, camera_to_world=translation())
        before = client.list_sessions()[0].stats.voxels
        result = []
        thread = threading.Thread(target=lambda: result.append(client.export_map(sid, "voxels_npz")))
        thread.start()
        assert entered.wait(30)
        # while the file is being encoded, the same session integrates a frame (the lock is free)
        moved = client.integrate_frame(sid, rgb, depth, camera_to_world=translation(x=0.5))
        assert moved.integrated and moved.stats.voxels > before
        proceed.set()
        thread.join(30)
        npz = np.load(io.BytesIO(result[0]))
        assert len(npz["coords"]) == before  # the map as it was when the export began
        assert (npz["labels"] == BRICK).all()


def test_tsdf_growth_is_capped_per_session(server_factory):
    server, port = server_factory(max_tsdf_blocks=150)
    rgb, depth = wall_frame(BRICK)
    with MatmapClient(f"127.0.0.1:{port}") as client:
        sid = client.create_session(INTRINSICS, voxel_size_m=0.01, enable_tsdf=True)
        assert client.integrate_frame(sid, rgb, depth, camera_to_world=translation()).integrated
        tsdf = _owned(server, sid).tsdf
        held = tsdf.blocks
        assert 0 < held <= 150
        voxels = client.list_sessions()[0].stats.voxels
        code, details = status_of(lambda: client.integrate_frame(sid, rgb, depth,
                                                                 camera_to_world=translation(x=2.0)))
        assert code == RE and "max_tsdf_blocks=150" in details and "nothing was integrated" in details, details
        assert tsdf.blocks == held and client.list_sessions()[0].stats.voxels == voxels  # nothing changed
        # frames over the blocks it holds still integrate (the camera came back)
        assert client.integrate_frame(sid, rgb, depth, camera_to_world=translation(x=0.001)).integrated
        assert tsdf.blocks <= 150
        assert len(client.export_map(sid, "mesh_ply")) > 0
    assert health(port) == "SERVING"


def test_sessions_and_calls_are_priced_against_the_memory_budget(server_factory):
    rss = budgets.process_rss_bytes()
    server, port = server_factory(memory_budget_bytes=rss + (400 << 20), default_max_voxels=50_000_000)
    capacity = server.memory.capacity
    assert capacity > 100 << 20, capacity
    max_voxels = int(0.4 * capacity) // budgets.MAP_BYTES_PER_VOXEL  # each session reserves 40% of it
    with MatmapClient(f"127.0.0.1:{port}") as client:
        first = client.create_session(INTRINSICS, max_voxels=max_voxels)
        client.create_session(INTRINSICS, max_voxels=max_voxels)
        code, details = status_of(lambda: client.create_session(INTRINSICS, max_voxels=max_voxels))
        assert code == RE and "memory_budget_bytes" in details and "config.max_voxels" in details, details
        snapshot = client.save_session(first).snapshot_id  # a loaded session is priced the same, before its map is read
        code, details = status_of(lambda: client.load_session(snapshot))
        assert code == RE and "memory_budget_bytes" in details, details
        # a call that cannot fit beside the sessions is refused at once, naming the budget
        image = palette_image(BRICK, 2600, 2600)  # ~150 MB estimate > the 20% left
        code, details = status_of(lambda: client.segment(image))
        assert code == RE and "memory_budget_bytes" in details, details
        assert health(port) == "SERVING"
        client.close_session(first)  # its reservation is returned
        assert client.segment(image).labels.shape == (2600, 2600)
        client.create_session(INTRINSICS, max_voxels=max_voxels)
        assert len(client.list_sessions()) == 2
    assert server.memory.reserved == 2 * budgets.session_bytes(max_voxels)
