"""The asyncio client (grpc.aio) against a real server."""
from __future__ import annotations

import asyncio

import grpc
import numpy as np
import pytest
from client_helpers import HEIGHT, INTRINSICS, WIDTH, translation

from matmap.client import AsyncMatmapClient, MatmapError
from matmap.v1 import types_pb2


def test_async_segmentation_stream_and_errors(address, rgb):
    async def main():
        async with AsyncMatmapClient(address, timeout_s=60) as client:
            assert await client.health() == "SERVING"
            seg = await client.segment(rgb, return_probabilities=True)
            assert seg.labels.shape == (HEIGHT, WIDTH) and seg.probabilities.shape[1:] == (HEIGHT, WIDTH)

            async def images():
                for _ in range(3):
                    yield rgb
            results = [r async for r in client.stream_segment(images())]
            assert [r.response.sequence for r in results] == [0, 1, 2]
            bad = types_pb2.Image(width=WIDTH, height=HEIGHT, encoding=types_pb2.ENCODING_RGB8, data=b"\0")
            with pytest.raises(MatmapError) as err:
                await client.segment(bad)
            assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "image.data" in err.value.details()
            with pytest.raises(MatmapError) as late:
                await client.segment(rgb, timeout_s=1e-4)
            assert late.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
            # concurrent calls on one channel
            many = await asyncio.gather(*(client.segment(rgb) for _ in range(4)))
            assert all(np.array_equal(m.labels, many[0].labels) for m in many)
    asyncio.run(main())


def test_async_session_round_trip_and_resume(address, rgb, wall_depth_mm):
    async def main():
        async with AsyncMatmapClient(address, timeout_s=60) as client:
            sid = await client.create_session(INTRINSICS, voxel_size_m=0.05, max_depth_m=3.0)
            first = await client.integrate_frame(sid, rgb, wall_depth_mm, camera_to_world=translation())
            assert first.integrated and first.voxels_updated > 0
            summary = await client.integrate_frames(sid, [(rgb, wall_depth_mm, translation(x=0.01))])
            assert summary.frames_integrated == 1
            wall = await client.query_box(sid, [-2, -2, 0.9], [2, 2, 1.1])
            assert wall.voxel_count > 0
            assert (await client.export_map(sid, "points_ply")).startswith(b"ply\n")
            await client.close_session(sid, save=True)
            resumed = await client.call_resuming(sid, client.query_box, [-2, -2, 0.9], [2, 2, 1.1])
            assert resumed.voxel_count == wall.voxel_count
            assert sid in {s.session_id for s in await client.list_sessions()}
            await client.close_session(sid)
    asyncio.run(main())
