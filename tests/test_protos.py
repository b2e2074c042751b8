"""The committed Python stubs are exactly what protoc makes of protos/ (no drift)."""
from __future__ import annotations

from pathlib import Path

import pytest

from matmap.devkit import protogen

pytest.importorskip("grpc_tools", reason="grpcio-tools (dev extra) regenerates the stubs")


def test_stubs_match_protos(tmp_path: Path) -> None:
    generated = protogen.generate(tmp_path)
    assert generated, "protoc produced no files"
    committed_dir = protogen.STUB_ROOT / "matmap" / "v1"
    names = sorted(p.name for p in generated)
    committed = sorted(p.name for p in committed_dir.glob("*_pb2*.py*"))
    assert names == committed, f"stub set differs: generated {names}, committed {committed}"
    for path in generated:
        want = path.read_bytes()
        have = (committed_dir / path.name).read_bytes()
        assert have == want, f"client/matmap/v1/{path.name} drifted from protos/: run `make protos`"


def test_contract_has_the_v1_services() -> None:
    from matmap.v1 import mapping_pb2, segmentation_pb2

    seg = segmentation_pb2.DESCRIPTOR.services_by_name["Segmentation"]
    assert {m.name for m in seg.methods} >= {"Segment", "StreamSegment", "GetModelInfo"}
    mapping = mapping_pb2.DESCRIPTOR.services_by_name["Mapping"]
    assert {m.name for m in mapping.methods} >= {
        "CreateSession", "IntegrateFrame", "QueryRegion", "ExportMap", "SaveSession",
        "LoadSession", "CloseSession", "ListSessions",
    }
    assert seg.full_name == "matmap.v1.Segmentation"
    stream = seg.methods_by_name["StreamSegment"]
    assert stream.client_streaming and stream.server_streaming
