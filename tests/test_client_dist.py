"""matmap-client, the light client distribution (client/): one version with the server, only
numpy + grpcio (+ grpc's health stubs) + protobuf, <= 100 MB installed, and the client suite
(tests/client) passes in a venv that has nothing else, against a server from this install."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement

import matmap

REPO_ROOT = Path(__file__).resolve().parent.parent
CLIENT = REPO_ROOT / "client"
MAX_INSTALL_MB = 100


def _pyproject(path: Path) -> dict:
    return tomllib.loads(path.read_text())


def test_one_version_and_the_server_pins_its_client():
    server = [Requirement(r) for r in _pyproject(REPO_ROOT / "pyproject.toml")["project"]["dependencies"]]
    (pin,) = [r for r in server if r.name == "matmap-client"]
    assert str(pin.specifier) == f"=={matmap.__version__}", "bump the matmap-client pin with matmap.__version__"
    assert Path(matmap.__file__).resolve() == (CLIENT / "matmap" / "__init__.py").resolve()


def test_client_depends_on_grpc_protobuf_numpy_only():
    deps = {Requirement(r).name for r in _pyproject(CLIENT / "pyproject.toml")["project"]["dependencies"]}
    assert deps == {"numpy", "grpcio", "grpcio-health-checking", "protobuf", "googleapis-common-protos"}


def _du_mb(path: Path) -> float:
    out = subprocess.run(["du", "-sk", str(path)], capture_output=True, text=True, check=True).stdout
    return int(out.split()[0]) / 1024


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_fresh_venv_with_only_the_client(tmp_path):
    venv = tmp_path / "client-venv"
    base_python = getattr(sys, "_base_executable", sys.executable)
    subprocess.run([base_python, "-m", "venv", str(venv)], check=True, timeout=300)
    python = venv / "bin" / "python"
    bare_mb = _du_mb(venv)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV"))}
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    source = tmp_path / "client-src"  # a copy: building leaves build/ beside the sources
    shutil.copytree(CLIENT, source, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__", "cpp"))
    install = subprocess.run([str(python), "-m", "pip", "install", "-q", str(source)], capture_output=True,
                             text=True, env=env, timeout=900)
    assert install.returncode == 0, install.stderr[-3000:]
    added_mb = _du_mb(venv) - bare_mb
    print(f"\nmatmap-client install: venv {bare_mb:.0f} MB bare -> {bare_mb + added_mb:.0f} MB (+{added_mb:.1f} MB)")
    assert added_mb <= MAX_INSTALL_MB, f"pip install ./client added {added_mb:.1f} MB"
    only = subprocess.run([str(python), "-c", "import matmap.client, matmap.v1\n"
                           "try:\n    import matmap.service\nexcept ImportError:\n    print('client only')"],
                          capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
    assert only.stdout.strip() == "client only", only.stderr
    tools = subprocess.run([str(python), "-m", "pip", "install", "-q", "pytest"], capture_output=True, text=True,
                           env=env, timeout=600)
    assert tools.returncode == 0, tools.stderr[-3000:]
    suite = subprocess.run([str(python), "-m", "pytest", "-q", str(REPO_ROOT / "tests" / "client")],
                           capture_output=True, text=True, cwd=tmp_path, timeout=900,
                           env=env | {"MATMAP_SERVER_PYTHON": sys.executable})
    assert suite.returncode == 0, suite.stdout[-4000:] + suite.stderr[-2000:]
    assert " passed" in suite.stdout and "failed" not in suite.stdout
