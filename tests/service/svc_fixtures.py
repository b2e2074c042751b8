"""Fixtures: a tiny contract-conforming model, a real server on a loopback port, clients.

Not a conftest.py on purpose: tests/test_no_torch.py imports the root `conftest` by name, and
a second conftest module would shadow it. Test modules import these fixtures explicitly.
"""
from __future__ import annotations

from pathlib import Path

import pytest

from svc_helpers import make_settings, start_server
from svc_tiny_model import build_model_dir

from matmap.client import MatmapClient


@pytest.fixture(scope="session")
def tiny_model_dir(tmp_path_factory) -> Path:
    return build_model_dir(tmp_path_factory.mktemp("tiny_model"))


@pytest.fixture(scope="module")
def running(tiny_model_dir, tmp_path_factory):
    """(server, port) of a started, ready server with the tiny model."""
    settings = make_settings(tiny_model_dir, tmp_path_factory.mktemp("snapshots"))
    server, port = start_server(settings)
    assert server.wait_ready(30), server.state.load_error
    yield server, port
    server.stop()


@pytest.fixture()
def client(running):
    _, port = running
    with MatmapClient(f"127.0.0.1:{port}", timeout_s=30) as c:
        yield c
