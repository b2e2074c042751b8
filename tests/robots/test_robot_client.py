"""The Python client's robot calls (issue 15): integrate_stream with per-frame answers and frame
ids, get_session / map_bounds, and the status details of a refused call."""
from __future__ import annotations

import sys
from pathlib import Path

import grpc
import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "service"))
from svc_helpers import INTRINSICS, make_settings, start_server, translation, wall_frame  # noqa: E402
from svc_tiny_model import build_model_dir  # noqa: E402

from matmap.client import MatmapClient, MatmapError  # noqa: E402
from matmap.v1 import mapping_pb2  # noqa: E402


@pytest.fixture(scope="module")
def target(tmp_path_factory):
    model = build_model_dir(tmp_path_factory.mktemp("model"))
    server, port = start_server(make_settings(model, tmp_path_factory.mktemp("snap")))
    assert server.wait_ready(60), server.state.load_error
    yield f"127.0.0.1:{port}"
    server.stop()


@pytest.fixture()
def client(target):
    with MatmapClient(target, timeout_s=30) as c:
        yield c


def test_integrate_stream_and_bounds(client):
    sid = client.create_session(INTRINSICS, voxel_size_m=0.05, world_frame_id="odom")
    assert client.map_bounds(sid) is None
    rgb, depth = wall_frame(3, depth_m=1.0)
    bad_depth = np.zeros((5, 5), np.uint16)  # wrong size: refused, the stream goes on
    frames = [(rgb, depth, translation(x=0.0)), (rgb, bad_depth, translation(x=0.05)), (rgb, depth, translation(x=0.1))]
    answers = list(client.integrate_stream(sid, frames, frame_id="camera_color_optical_frame", world_frame_id="odom"))
    assert [a.WhichOneof("outcome") for a in answers] == ["result", "error", "result"]
    assert answers[1].error.code_name == "INVALID_ARGUMENT"
    assert answers[1].error.field_violations[0].field == "frame.depth"
    assert answers[0].result.frame_id == "camera_color_optical_frame" and answers[2].result.integrated
    lo, hi = client.map_bounds(sid)
    assert lo[2] <= 1.0 < hi[2] and hi[2] - lo[2] <= 0.15
    info = client.get_session(sid)
    assert info.session.config.world_frame_id == "odom" and info.session.stats.frames_integrated == 2
    client.close_session(sid)


def test_refused_call_carries_details(client):
    sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
    rgb, depth = wall_frame(3)
    with pytest.raises(MatmapError) as err:
        client.integrate_frame(sid, rgb, depth, camera_to_world=translation(), world_frame_id="elsewhere")
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    details = err.value.status_details()
    assert details["reason"] == "INVALID_FIELD"
    assert details["field_violations"][0][0] == "camera_to_world.frame_id"
    client.close_session(sid)
    assert mapping_pb2.IntegrateStreamResponse  # the stubs have the new messages


def test_async_client_streams_per_frame(target):
    import asyncio

    from matmap.client import AsyncMatmapClient

    async def main():
        async with AsyncMatmapClient(target, timeout_s=30) as aclient:
            sid = await aclient.create_session(INTRINSICS, voxel_size_m=0.05)
            rgb, depth = wall_frame(3)
            answers = [a async for a in aclient.integrate_stream(sid, [(rgb, depth, translation()),
                                                                       (rgb, depth[:5, :5], translation())])]
            info = await aclient.get_session(sid)
            await aclient.close_session(sid)
            return answers, info
    answers, info = asyncio.run(main())
    assert answers[0].result.integrated and answers[1].error.field_violations[0].field == "frame.depth"
    assert info.session.stats.frames_integrated == 1 and info.session.stats.HasField("bounds")
