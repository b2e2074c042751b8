"""The service's CLI commands: `matmap segment` (local and --server) and `matmap map`."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from svc_fixtures import running, tiny_model_dir  # noqa: F401 (fixtures)
from svc_tiny_model import palette_image

from matmap.service.cli import app

SHARED = Path(__file__).resolve().parents[3] / "shared" / "data"


@pytest.fixture()
def brick_wood_png(tmp_path) -> Path:
    image = np.concatenate([palette_image(0, 60, 40), palette_image(22, 60, 40)], axis=1)
    path = tmp_path / "two.png"
    cv2.imwrite(str(path), image[:, :, ::-1])
    return path


def test_segment_local_writes_overlay(brick_wood_png, tiny_model_dir, tmp_path):
    out = tmp_path / "overlay.png"
    result = CliRunner().invoke(app, ["segment", str(brick_wood_png), "--model-dir", str(tiny_model_dir),
                                      "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "brick" in result.output and "wood" in result.output and "local onnxruntime" in result.output
    assert cv2.imread(str(out)) is not None


def test_segment_via_server_with_depth(brick_wood_png, running, tmp_path):
    _, port = running
    depth = tmp_path / "depth.png"
    cv2.imwrite(str(depth), np.full((60, 80), 1500, np.uint16))
    result = CliRunner().invoke(app, ["segment", str(brick_wood_png), "--server", f"127.0.0.1:{port}",
                                      "--depth", str(depth)])
    assert result.exit_code == 0, result.output
    assert "server 127.0.0.1" in result.output and "1.50" in result.output  # median depth column


def test_map_redwood_sequence(tiny_model_dir, tmp_path):
    folder = SHARED / "rgbd" / "redwood_livingroom"
    if not folder.is_dir():
        pytest.skip(f"real data folder {folder} is absent (a fresh clone has no ../shared/data)")
    out = tmp_path / "map"
    result = CliRunner().invoke(app, ["map", str(folder), "--out", str(out), "--model-dir", str(tiny_model_dir),
                                      "--max-frames", "3", "--voxel-size", "0.05"])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 3 and summary["frames_integrated"] == 3 and summary["pose_source"] == "file"
    assert summary["voxels"] > 1000 and summary["classes"]
    assert (out / "map.ply").read_bytes().startswith(b"ply") and cv2.imread(str(out / "map.png")) is not None
