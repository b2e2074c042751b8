"""service.launch: the one way tools and tests start a server (in process or `matmap serve`)."""
from __future__ import annotations

import pytest

from svc_fixtures import tiny_model_dir  # noqa: F401 (fixture)
from svc_helpers import make_settings

from matmap.client import MatmapClient
from matmap.service.launch import local_server


def test_local_server_yields_once_the_model_is_loaded(tiny_model_dir, tmp_path):
    with local_server(make_settings(tiny_model_dir, tmp_path / "snap")) as (server, address):
        assert server.state.ready.is_set() and address.startswith("127.0.0.1:")
        with MatmapClient(address) as client:
            assert len(client.model_info().classes) == 23


def test_local_server_names_the_load_error(tmp_path):
    bad = tmp_path / "model"
    bad.mkdir()
    (bad / "segmenter.onnx").write_bytes(b"not an onnx file")
    with pytest.raises(RuntimeError, match="did not load"):
        with local_server(make_settings(bad, tmp_path / "snap"), ready_timeout_s=60):
            pass
