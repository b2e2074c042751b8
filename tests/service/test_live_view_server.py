"""The server's live-view option (Settings.live_view, `matmap serve --live-view`): every mapping
session's frames and map go to rerun, one recording per session, read back here from the
folder destination (rerun-sdk, `view` extra; skips without it)."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rerun", reason="rerun-sdk not installed (pip install '.[view]')")

from rrd_read import columns as _columns  # noqa: E402
from svc_helpers import INTRINSICS, make_settings, start_server, translation, wall_frame  # noqa: E402
from svc_tiny_model import build_model_dir  # noqa: E402

from matmap.client import MatmapClient  # noqa: E402


def test_every_session_is_pushed_to_its_own_recording(tmp_path):
    views = tmp_path / "views"
    settings = make_settings(build_model_dir(tmp_path / "model"), tmp_path / "snap", live_view=str(views),
                             live_view_map_every_s=1000.0)  # the map goes at the first frame and at close
    server, port = start_server(settings)
    try:
        assert server.wait_ready(60), server.state.load_error
        with MatmapClient(f"127.0.0.1:{port}") as client:
            sessions = []
            for material in (0, 1):
                sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
                for i in range(3):
                    rgb, depth = wall_frame(material, 1.0 + 0.05 * i)
                    client.integrate_frame(sid, rgb, depth, camera_to_world=translation(x=0.1 * i), depth_scale=1000.0)
                voxels = client.get_session(sid).session.stats.voxels
                client.close_session(sid)
                sessions.append((sid, material, voxels))
    finally:
        server.stop()
    assert sorted(p.name for p in views.iterdir()) == sorted(f"{sid}.rrd" for sid, _, _ in sessions)
    for sid, material, voxels in sessions:
        cols = _columns(views / f"{sid}.rrd")
        translations = cols["/world/camera"]["Transform3D:translation"]
        assert [row[0][0] for row in translations] == pytest.approx([0.0, 0.1, 0.2])  # the poses used
        labels = cols["/world/camera/image/labels"]["SegmentationImage:buffer"]
        assert len(labels) == 3 and set(labels[0][0]) == {material}  # the tiny model labels the wall
        maps = cols["/world/map"]["Points3D:positions"]
        assert len(maps) == 2                          # after the first frame, and the final one at close
        assert len(maps[-1]) == voxels > 0
        (class_ids,) = cols["/world/map"]["Points3D:class_ids"][-1:]
        assert np.unique(class_ids).tolist() == [material]


def test_live_view_without_rerun_refuses_to_start(tmp_path, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_rerun(name, *args, **kwargs):
        if name == "rerun" or name.startswith("rerun."):
            raise ImportError("no rerun here")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_rerun)
    from matmap.service.cli_errors import CliError
    with pytest.raises(CliError, match=r"pip install 'matmap\[view\]'"):
        start_server(make_settings(tmp_path / "model", tmp_path / "snap", live_view=str(tmp_path / "v")))
