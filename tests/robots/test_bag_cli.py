"""`matmap map BAG` and `matmap export-bag`: through a real server (tiny model), a bag of the
Redwood frames gives the folder's voxels, and the exported bag reads back into the same cloud."""
from __future__ import annotations

import io
import json
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags", reason="rosbags (ros / dev extra) reads and writes ROS 2 bags")

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "service"))
from bag_fixtures import OPTICAL, WORLD, write_rgbd_bag  # noqa: E402
from svc_tiny_model import build_model_dir  # noqa: E402

from matmap.devkit import bag_export, map_cli  # noqa: E402
from matmap.mapper.ros_bag_writer import read_clouds  # noqa: E402
from matmap.mapper.sequences import open_sequence  # noqa: E402
from matmap.client import MatmapClient  # noqa: E402

REDWOOD = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "rgbd" / "redwood_livingroom"


def _folder_voxels(address, folder):
    with MatmapClient(address, timeout_s=None) as client:
        sid = client.create_session(folder.intrinsics, voxel_size_m=0.02, pose_source="client")
        frames = ((f.rgb, np.clip(np.rint(f.depth_m * 1000.0), 0, 65535).astype(np.uint16), f.camera_to_world)
                  for f in folder)
        summary = client.integrate_frames(sid, frames, depth_scale=1000.0)
        voxels = dict(np.load(io.BytesIO(client.export_map(sid, "voxels_npz"))))
        client.close_session(sid)
    return summary, voxels


def _sorted(arrays):
    order = np.lexsort(arrays["centers"].T)
    return {k: arrays[k][order] for k in ("centers", "labels", "colors", "confidence")}


@pytest.mark.shared_data
def test_map_and_export_bag_match_the_folder(tmp_path):
    if not REDWOOD.is_dir():
        pytest.skip(f"{REDWOOD} is absent (shared data)")
    folder = open_sequence(REDWOOD)
    bag_path = write_rgbd_bag(tmp_path / "redwood_mcap", list(folder), folder.intrinsics)
    model = build_model_dir(tmp_path / "model")
    with map_cli.loopback_server(model, tmp_path / "snap", working_width=160, working_height=120,
                                 intra_op_threads=1) as address:
        summary, want = _folder_voxels(address, folder)
        assert summary.frames_integrated == len(folder) and want["labels"].size > 10_000
        report = map_cli.run(bag_path, server=address, token=None, out=tmp_path / "map", voxel_size_m=0.02)
        exported = bag_export.export_bag(bag_path, tmp_path / "labelled", server=address)
    # matmap map BAG: the same voxel count and per-class counts as the folder
    assert report["frames_integrated"] == len(folder) and report["voxels"] == want["labels"].size
    labels, counts = np.unique(want["labels"], return_counts=True)
    assert {c["class"]: c["voxels"] for c in report["classes"]} == \
        {str(want["classes"][k]): int(n) for k, n in zip(labels, counts)}
    # matmap export-bag: the same voxels, and the bag's cloud reads back exactly
    assert exported["frames_integrated"] == len(folder)
    assert (exported["world_frame"], exported["camera_frame"]) == (WORLD, OPTICAL)
    a, b = _sorted(want), _sorted(exported["voxels_arrays"])
    for key in ("centers", "labels", "colors"):
        assert np.array_equal(a[key], b[key]), key
    np.testing.assert_allclose(a["confidence"], b["confidence"], rtol=1e-6)
    (cloud,) = read_clouds(tmp_path / "labelled")
    c = _sorted(cloud)
    for key in ("centers", "labels", "colors", "confidence"):
        assert np.array_equal(c[key], b[key].astype(c[key].dtype)), key
    from rosbags.highlevel import AnyReader
    with AnyReader([tmp_path / "labelled"]) as reader:
        topics = {c.topic: c.msgcount for c in reader.connections}
    assert topics["/matmap/labels"] == topics["/matmap/overlay"] == topics["/matmap/camera_info"] == len(folder)
    assert topics["/tf"] == len(folder) and topics["/matmap/map"] == 1


def test_cli_options_reach_the_bag_reader(tmp_path):
    """`matmap map BAG --depth-topic ... --world-frame ...` and `matmap export-bag` parse and run
    (typer wiring), and a wrong topic is a one-line error naming the topics."""
    from typer.testing import CliRunner

    from matmap.service.cli import app
    from bag_fixtures import write_rgbd_bag as write
    from test_bags import K_SMALL, _frames

    bag = write(tmp_path / "small_mcap", _frames(2), K_SMALL)
    model = build_model_dir(tmp_path / "model")
    runner = CliRunner()
    done = runner.invoke(app, ["map", str(bag), "--out", str(tmp_path / "m"), "--model-dir", str(model),
                               "--depth-topic", "/camera/aligned_depth_to_color/image_raw", "--world-frame", "map",
                               "--voxel-size", "0.05"])
    assert done.exit_code == 0, done.output
    report = json.loads((tmp_path / "m" / "summary.json").read_text())
    assert report["frames_integrated"] == 2 and report["voxels"] > 0
    done = runner.invoke(app, ["export-bag", str(bag), str(tmp_path / "out"), "--model-dir", str(model),
                               "--storage", "sqlite3", "--voxel-size", "0.05"])
    assert done.exit_code == 0, done.output
    (cloud,) = read_clouds(tmp_path / "out")
    assert cloud["labels"].size == report["voxels"]
    from matmap.service.cli_errors import INPUT, CliError
    for command in (["map", str(bag), "--out", str(tmp_path / "x")], ["export-bag", str(bag), str(tmp_path / "y")]):
        done = runner.invoke(app, command + ["--model-dir", str(model), "--depth-topic", "/nope"])
        assert isinstance(done.exception, CliError) and done.exception.code == INPUT, done.output
        assert "depth topic '/nope' is not in the bag" in done.exception.message
