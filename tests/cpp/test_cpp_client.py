"""A C++ client built from protos/matmap/v1 alone (client/cpp, CMake + Debian's gRPC C++) drives
the same path as the Node client: GetModelInfo, Segment, a mapping session with a per-frame
IntegrateStream (one frame refused), GetSession's map bounds, a refused request."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests" / "service"))

from svc_tiny_model import build_model_dir  # noqa: E402

from matmap.mapper.classes import MINC_CLASSES  # noqa: E402
from matmap.service.config import Settings  # noqa: E402
from matmap.service.launch import local_server  # noqa: E402


def _missing_toolchain() -> str | None:
    for tool in ("cmake", "c++", "protoc", "grpc_cpp_plugin", "pkg-config"):
        if shutil.which(tool) is None:
            return f"{tool} is not installed (Debian: cmake g++ libgrpc++-dev protobuf-compiler-grpc)"
    if subprocess.run(["pkg-config", "--exists", "grpc++"]).returncode != 0:
        return "grpc++ development files are not installed (Debian: libgrpc++-dev)"
    return None


@pytest.fixture(scope="module")
def example(tmp_path_factory) -> Path:
    reason = _missing_toolchain()
    if reason:
        pytest.skip(reason)
    build = tmp_path_factory.mktemp("cpp-build")
    for step in (["cmake", "-S", str(REPO / "client" / "cpp"), "-B", str(build), "-DCMAKE_BUILD_TYPE=Release"],
                 ["cmake", "--build", str(build), "-j2"]):
        done = subprocess.run(step, capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return build / "matmap_example"


def test_cpp_client(example, tmp_path):
    model_dir = build_model_dir(tmp_path / "model")
    settings = Settings(host="127.0.0.1", port=0, metrics_port=0, model_dir=model_dir, snapshot_dir=tmp_path / "s",
                        working_width=64, working_height=48, intra_op_threads=1)
    with local_server(settings, ready_timeout_s=60) as (_server, address):
        done = subprocess.run([str(example), address], capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        seen = json.loads(done.stdout)
    assert seen["classes"] == len(MINC_CLASSES) and seen["crf_iterations"] == 5
    assert seen["segment"] == {"width": 80, "height": 60, "labels": [0], "sequence": 5}
    assert seen["created"] and seen["integrated"] and seen["points"] == 80 * 60
    assert seen["query"]["voxel_count"] > 0 and seen["query"]["dominant"] == "brick"
    assert seen["query"]["confidence"] > 0.8
    # IntegrateStream: the refused middle frame gets its own error, the others are fused.
    assert [a["index"] for a in seen["stream"]] == [0, 1, 2]
    assert [a["sequence"] for a in seen["stream"]] == [10, 11, 12]
    assert seen["stream"][1]["error"] == "INVALID_ARGUMENT"
    assert "frame.depth.depth_scale" in seen["stream"][1]["fields"]
    assert [seen["stream"][i]["integrated"] for i in (0, 2)] == [True, True]
    assert seen["stream"][0]["frame_id"] == "camera_color_optical_frame"
    assert seen["frames_integrated"] == 3
    # GetSession's bounds hold the wall at z = 1 m (outer faces of 5 cm voxels).
    assert seen["has_bounds"] and seen["bounds_min_z"] <= 1.0 <= seen["bounds_max_z"]
    assert seen["bad_request_code"] == "INVALID_ARGUMENT"
    assert seen["closed"]


def test_cpp_client_reports_an_unreachable_server(example):
    done = subprocess.run([str(example), "127.0.0.1:1"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 1
    assert "GetModelInfo failed: 14" in done.stderr   # UNAVAILABLE, within the 20 s deadline
