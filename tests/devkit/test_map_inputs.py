"""`matmap map` takes the camera, depth unit and poses from flags or the folder by one rule, says
which it used, and records them in summary.json (through a real server)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "service"))
from svc_helpers import make_settings, start_server  # noqa: E402
from svc_tiny_model import build_model_dir, palette_image  # noqa: E402

from matmap.devkit import depth_rules  # noqa: E402
from matmap.service.cli import app  # noqa: E402
from matmap.service.cli_errors import INPUT, CliError  # noqa: E402


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("map_inputs")
    srv, port = start_server(make_settings(build_model_dir(root / "model"), root / "snap"))
    assert srv.wait_ready(60), srv.state.load_error
    yield f"127.0.0.1:{port}"
    srv.stop()


def _redwood(root: Path, depth_units: int) -> Path:
    (root / "color").mkdir(parents=True)
    (root / "depth").mkdir()
    for i in range(2):
        cv2.imwrite(str(root / "color" / f"{i:06d}.png"), palette_image(0, 48, 64)[:, :, ::-1])
        cv2.imwrite(str(root / "depth" / f"{i:06d}.png"), np.full((48, 64), depth_units, np.uint16))
    return root


def _map(server, folder, out, *flags):
    result = CliRunner().invoke(app, ["map", str(folder), "--server", server, "--out", str(out), *flags])
    assert result.exit_code == 0, result.output
    return result.output, json.loads((out / "summary.json").read_text())


def test_flags_are_used_said_and_recorded(server, tmp_path):
    seq = _redwood(tmp_path / "seq", depth_units=7500)  # 1.5 m at 5000 units/m
    camera = tmp_path / "camera.json"
    camera.write_text(json.dumps({"width": 64, "height": 48, "intrinsic_matrix": [50, 0, 0, 0, 52, 0, 31.5, 23.5, 1]}))
    poses = tmp_path / "poses.log"
    poses.write_text("".join(f"{i} {i} 2\n1 0 0 {0.05 * i}\n0 1 0 0\n0 0 1 0\n0 0 0 1\n" for i in range(2)))
    output, summary = _map(server, seq, tmp_path / "out", "--depth-scale", "5000", "--intrinsics", str(camera),
                           "--trajectory", str(poses))
    assert "depth scale 5000 units/m (--depth-scale 5000)" in output
    assert summary["depth_scale"] == 5000 and summary["depth_scale_source"] == "--depth-scale 5000"
    assert summary["intrinsics"]["fx"] == 50 and summary["intrinsics"]["fy"] == 52
    assert summary["intrinsics_source"] == f"--intrinsics {camera}"
    assert summary["trajectory"] == str(poses) and summary["pose_source"] == "file"
    assert summary["voxels"] > 0


def test_defaults_follow_the_folder_layout(server, tmp_path):
    seq = _redwood(tmp_path / "seq", depth_units=1500)
    result = CliRunner().invoke(app, ["map", str(seq), "--server", server, "--out", str(tmp_path / "bad")])
    error = result.exception  # CliRunner calls the app without cli_errors.run: the CliError itself
    assert isinstance(error, CliError) and error.code == INPUT and "640x480" in error.message
    assert "pass --intrinsics" in error.message
    (seq / "camera.json").write_text(json.dumps({"width": 64, "height": 48,
                                                 "intrinsic_matrix": [60, 0, 0, 0, 60, 0, 31.5, 23.5, 1]}))
    output, summary = _map(server, seq, tmp_path / "out")
    assert summary["intrinsics"]["fx"] == 60  # the JSON beside the images
    assert summary["depth_scale"] == 1000 and "millimetres" in summary["depth_scale_source"]
    assert "depth scale 1000 units/m" in output
    assert summary["trajectory"] is None and summary["pose_source"] == "odometry"


def test_one_rule_for_folders_and_single_depth_images(tmp_path):
    tum = tmp_path / "tum"
    (tum / "depth").mkdir(parents=True)
    (tum / "rgb.txt").write_text("")
    assert depth_rules.for_folder(tum, None)[0] == 5000
    assert depth_rules.for_depth_image(tum / "depth" / "1.png", None)[0] == 5000  # segment --depth
    assert depth_rules.for_depth_image(tmp_path / "x.png", None)[0] == 1000
    assert depth_rules.for_depth_image(tum / "depth" / "1.png", 1000.0) == (1000.0, "--depth-scale 1000")
