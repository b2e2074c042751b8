"""A second language calls the service: Node's @grpc/grpc-js + @grpc/proto-loader (from npm)
load protos/matmap/v1 at run time and drive GetModelInfo, Segment and a mapping session
(IntegrateFrame, the per-frame IntegrateStream with one refused frame, GetSession bounds)."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(REPO / "tests" / "service"))

from svc_tiny_model import build_model_dir  # noqa: E402

from matmap.mapper.classes import MINC_CLASSES  # noqa: E402
from matmap.service.config import Settings  # noqa: E402
from matmap.service.launch import local_server  # noqa: E402


@pytest.fixture(scope="module")
def node_modules() -> Path:
    if shutil.which("node") is None or shutil.which("npm") is None:
        pytest.skip("node/npm are not installed on this machine")
    modules = HERE / "node_modules"
    if not (modules / "@grpc" / "grpc-js").is_dir() or not (modules / "@grpc" / "proto-loader").is_dir():
        command = ["npm", "ci"] if (HERE / "package-lock.json").is_file() else ["npm", "install"]
        subprocess.run(command + ["--no-audit", "--no-fund", "--loglevel=error"], cwd=HERE, check=True,
                       timeout=300)
    return modules


def test_node_client(node_modules, tmp_path):
    model_dir = build_model_dir(tmp_path / "model")
    settings = Settings(host="127.0.0.1", port=0, metrics_port=0, model_dir=model_dir, snapshot_dir=tmp_path / "s",
                        working_width=64, working_height=48, intra_op_threads=1)
    with local_server(settings, ready_timeout_s=60) as (_server, address):
        done = subprocess.run(["node", str(HERE / "client.js"), address, str(REPO / "protos")],
                              cwd=HERE, capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        seen = json.loads(done.stdout)
    assert seen["classes"] == list(MINC_CLASSES) and seen["crf_iterations"] == 5
    assert seen["segment"] == {"width": 80, "height": 60, "encoding": "ENCODING_LABELS_8UC1", "labels": [0], "sequence": 5}
    assert seen["created"] and seen["integrated"] and seen["points"] == 80 * 60
    assert seen["query"]["voxel_count"] > 0 and seen["query"]["dominant"] == "brick"
    assert seen["query"]["confidence"] > 0.8
    assert seen["bad_request_code"] == "INVALID_ARGUMENT"
    assert seen["stream"] == [
        {"index": 0, "integrated": True, "frame_id": "camera_optical", "model": True},
        {"index": 1, "error": "INVALID_ARGUMENT", "reason": "INVALID_FIELD", "fields": ["frame.depth.depth_scale"]},
        {"index": 2, "integrated": True, "frame_id": "camera_optical", "model": True}]
    assert seen["bounds"][0] <= 1.0 < seen["bounds"][1]
    assert seen["closed"]
