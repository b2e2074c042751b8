"""`buf lint` (STANDARD, exceptions excused in the .proto files) and `buf breaking` against the
released v1 contract (protos/v1-release.binpb) pass; buf comes from npm (@bufbuild/buf, npm ci)."""
from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
PROTOS = HERE.parents[1] / "protos"


@pytest.fixture(scope="module")
def buf(tmp_path_factory) -> list[str]:
    if shutil.which("node") is None or shutil.which("npm") is None:
        pytest.skip("node/npm are not installed on this machine (buf comes from npm)")
    binary = HERE / "node_modules" / ".bin" / "buf"
    if not binary.exists():
        subprocess.run(["npm", "ci", "--no-audit", "--no-fund", "--loglevel=error"], cwd=HERE, check=True, timeout=300)
    return [str(binary)]


def _run(buf, args, cwd, tmp_path):
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path), "BUF_CACHE_DIR": str(tmp_path / "cache")}
    return subprocess.run(buf + args, cwd=cwd, capture_output=True, text=True, timeout=120, env=env)


def test_buf_lint_standard(buf, tmp_path):
    done = _run(buf, ["lint"], PROTOS, tmp_path)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "STANDARD" in (PROTOS / "buf.yaml").read_text()


def test_buf_breaking_against_the_v1_release(buf, tmp_path):
    done = _run(buf, ["breaking", "--against", "v1-release.binpb"], PROTOS, tmp_path)
    assert done.returncode == 0, done.stdout + done.stderr


def test_buf_breaking_catches_a_renumbered_field(buf, tmp_path):
    """The check has teeth: moving a field number is reported against the same release image."""
    copy = tmp_path / "protos"
    shutil.copytree(PROTOS, copy)
    proto = copy / "matmap" / "v1" / "types.proto"
    text = proto.read_text()
    assert "double depth_scale = 5;" in text
    proto.write_text(text.replace("double depth_scale = 5;", "double depth_scale = 15;"))
    done = _run(buf, ["breaking", "--against", "v1-release.binpb"], copy, tmp_path)
    assert done.returncode != 0 and "depth_scale" in done.stdout + done.stderr
