"""The rerun live view (devkit/live_view.py, `view` extra): what a recording of a mapping run
holds, read back from the .rrd: entities, shapes, class ids and colours."""
from __future__ import annotations

import numpy as np
import pytest

rr = pytest.importorskip("rerun", reason="rerun-sdk not installed (pip install '.[view]')")
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "service"))
from rrd_read import columns as _columns  # noqa: E402

from matmap.devkit.live_view import MapView, confidence_colors  # noqa: E402
from matmap.mapper.geometry import Intrinsics  # noqa: E402

CLASSES = ["brick", "wood", "glass"]
PALETTE = [(200, 40, 40), (150, 100, 50), (40, 160, 220)]


def _record(tmp_path, color_by="material"):
    path = tmp_path / "run.rrd"
    view = MapView(str(path), classes=CLASSES, palette=PALETTE, recording_name="test run")
    k = Intrinsics(8, 6, 8.0, 8.0, 3.5, 2.5)
    labels = np.zeros((6, 8), np.uint8)
    labels[:, 4:] = 1
    for i in range(3):
        pose = np.eye(4)
        pose[0, 3] = 0.1 * i
        view.frame(i, np.full((6, 8, 3), 50 * i, np.uint8), pose, k, labels=labels)
    rng = np.random.default_rng(0)
    centers = np.concatenate([rng.uniform(0, 1, (30, 3)), rng.uniform(2, 3, (25, 3)), rng.uniform(5, 6, (3, 3))])
    voxel_labels = np.array([0] * 30 + [1] * 25 + [2] * 3, np.uint8)
    confidence = np.linspace(0.1, 1.0, len(centers)).astype(np.float32)
    view.voxel_map(centers, voxel_labels, confidence, 0.02, color_by=color_by)
    regions = view.regions(centers, voxel_labels, 0.02)
    view.close()
    return path, centers, confidence, regions


def test_recording_has_frames_poses_map_and_regions(tmp_path):
    path, centers, _, regions = _record(tmp_path)
    cols = _columns(path)
    assert {"/world", "/world/camera", "/world/camera/image", "/world/camera/image/labels", "/world/map",
            "/world/regions/brick", "/world/regions/wood"} <= cols.keys()
    assert regions == ["brick", "wood"] and "/world/regions/glass" not in cols  # 3 voxels: no box
    # the annotation context names and colours every class
    ((context,),) = cols["/world"]["AnnotationContext:context"]  # one row, one context
    infos = {c["class_id"]: c["class_description"]["info"] for c in context}
    assert [infos[i]["label"] for i in range(3)] == CLASSES
    assert infos[0]["color"] == (200 << 24) | (40 << 16) | (40 << 8) | 255  # RGBA packed
    # three camera poses along x, each frame an image and its labels
    translations = cols["/world/camera"]["Transform3D:translation"]
    assert [row[0][0] for row in translations] == pytest.approx([0.0, 0.1, 0.2])
    buffers = cols["/world/camera/image/labels"]["SegmentationImage:buffer"]
    assert len(buffers) == 3 and buffers[0][0] == [0, 0, 0, 0, 1, 1, 1, 1] * 6  # the labels, row-major
    fmt = cols["/world/camera/image/labels"]["SegmentationImage:format"][0][0]
    assert fmt["width"] == 8 and fmt["height"] == 6
    # the map: every voxel centre with its class id, one voxel wide
    (positions,) = cols["/world/map"]["Points3D:positions"]
    assert np.allclose(np.asarray(positions), centers.astype(np.float32))
    (class_ids,) = cols["/world/map"]["Points3D:class_ids"]
    assert np.bincount(class_ids).tolist() == [30, 25, 3]
    assert cols["/world/map"]["Points3D:radii"][0][0] == pytest.approx(0.01)
    (box,) = cols["/world/regions/wood"]["Boxes3D:half_sizes"]
    assert np.all(np.asarray(box[0]) > 0.4)


def test_confidence_colouring(tmp_path):
    path, _, confidence, _ = _record(tmp_path, color_by="confidence")
    cols = _columns(path)
    (colors,) = cols["/world/map"]["Points3D:colors"]
    assert "Points3D:class_ids" not in cols["/world/map"]
    expected = confidence_colors(confidence)
    packed = [(int(r) << 24) | (int(g) << 16) | (int(b) << 8) | 255 for r, g, b in expected]
    assert colors == packed
    assert tuple(expected[0]) != tuple(expected[-1])  # low and high confidence differ


def test_matmap_map_records_a_run(tmp_path):
    """`matmap map DIR --rerun FILE.rrd` through a real server: one labelled image per frame, a
    pose per frame, and as many map points as the run's summary counts voxels."""
    import json
    import sys
    from pathlib import Path

    import cv2
    from typer.testing import CliRunner

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "service"))
    from svc_helpers import make_settings, start_server
    from svc_tiny_model import build_model_dir, palette_image

    from matmap.service.cli import app

    seq = tmp_path / "seq"
    (seq / "color").mkdir(parents=True)
    (seq / "depth").mkdir()
    for i in range(3):
        cv2.imwrite(str(seq / "color" / f"{i:06d}.png"), palette_image(i % 2, 48, 64)[:, :, ::-1])
        cv2.imwrite(str(seq / "depth" / f"{i:06d}.png"), np.full((48, 64), 1200 + 10 * i, np.uint16))
    (seq / "camera.json").write_text(json.dumps({"width": 64, "height": 48,
                                                 "intrinsic_matrix": [60, 0, 0, 0, 60, 0, 31.5, 23.5, 1]}))
    server, port = start_server(make_settings(build_model_dir(tmp_path / "model"), tmp_path / "snap"))
    try:
        assert server.wait_ready(60), server.state.load_error
        rrd, out = tmp_path / "run.rrd", tmp_path / "out"
        result = CliRunner().invoke(app, ["map", str(seq), "--server", f"127.0.0.1:{port}", "--out", str(out),
                                          "--rerun", str(rrd), "--rerun-color", "confidence"])
        assert result.exit_code == 0, result.output
    finally:
        server.stop()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["rerun"] == str(rrd) and summary["voxels"] > 0
    cols = _columns(rrd)
    assert len(cols["/world/camera/image/labels"]["SegmentationImage:buffer"]) == 3
    assert cols["/world/camera/image"]["EncodedImage:media_type"] == [["image/jpeg"]] * 3  # JPEG frames
    (positions,) = cols["/world/map"]["Points3D:positions"]
    assert len(positions) == summary["voxels"]
    assert len(cols["/world/map"]["Points3D:colors"][0]) == summary["voxels"]


def test_view_follows_a_live_session(tmp_path):
    """`matmap view --server --session`: the session's map as the server holds it, with boxes."""
    import sys
    from pathlib import Path

    from typer.testing import CliRunner

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "service"))
    from svc_helpers import INTRINSICS, make_settings, start_server, translation, wall_frame
    from svc_tiny_model import build_model_dir

    from matmap.client import MatmapClient
    from matmap.service.cli import app

    server, port = start_server(make_settings(build_model_dir(tmp_path / "model"), tmp_path / "snap"))
    try:
        assert server.wait_ready(60), server.state.load_error
        with MatmapClient(f"127.0.0.1:{port}") as client:
            sid = client.create_session(INTRINSICS)
            rgb, depth = wall_frame(0)
            client.integrate_frame(sid, rgb, depth, camera_to_world=translation())
            rrd = tmp_path / "live.rrd"
            result = CliRunner().invoke(app, ["view", "--server", f"127.0.0.1:{port}", "--session", sid,
                                              "--rerun", str(rrd), "--updates", "2", "--every", "0.1"])
            assert result.exit_code == 0, result.output
            everything = client.query_box(sid, [-1e4] * 3, [1e4] * 3)
    finally:
        server.stop()
    cols = _columns(rrd)
    points = cols["/world/map"]["Points3D:positions"]
    assert len(points) == 2 and len(points[-1]) == everything.voxel_count > 0
    assert any(k.startswith("/world/regions/") for k in cols)


def test_demo_map_in_the_live_view(tmp_path):
    """`matmap demo --rerun FILE.rrd` (tiny model, small scene): every demo frame with its pose
    and labels, the demo's semantic voxel map with class ids, and a region box per material,
    as many map points as the demo's own voxel export."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "service"))
    from svc_helpers import make_settings, start_server
    from svc_tiny_model import build_model_dir

    from matmap.client import MatmapClient
    from matmap.devkit.demo import run_demo

    server, port = start_server(make_settings(build_model_dir(tmp_path / "model"), tmp_path / "snap"))
    rrd = tmp_path / "demo.rrd"
    try:
        assert server.wait_ready(60), server.state.load_error
        result = run_demo(tmp_path / "demo", frames=3, width=160, height=120, voxel_size_m=0.05,
                          server=f"127.0.0.1:{port}", rerun=str(rrd))
        with MatmapClient(f"127.0.0.1:{port}") as client:
            classes = list(client.model_info().classes)
    finally:
        server.stop()
    assert result.files["rerun"] == str(rrd)
    cols = _columns(rrd)
    assert len(cols["/world/camera"]["Transform3D:translation"]) == 3
    buffers = cols["/world/camera/image/labels"]["SegmentationImage:buffer"]
    assert len(buffers) == 3 and len(buffers[0][0]) == 160 * 120
    (positions,) = cols["/world/map"]["Points3D:positions"]
    (class_ids,) = cols["/world/map"]["Points3D:class_ids"]
    assert len(positions) == len(class_ids) > 100
    regions = {e.split("/")[-1] for e in cols if e.startswith("/world/regions/")}
    counts = np.bincount(class_ids, minlength=len(classes))
    assert regions == {classes[c] for c in np.flatnonzero(counts >= 20)}
