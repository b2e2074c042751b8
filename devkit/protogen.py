"""Generate the Python stubs of protos/matmap/v1/*.proto into client/matmap/v1/ (matmap-client).

`python -m matmap.devkit.protogen [OUT_DIR]` writes *_pb2.py, *_pb2.pyi and *_pb2_grpc.py; the
test suite regenerates into a temporary folder and fails if the committed stubs drift.
Needs grpcio-tools (dev extra), which the runtime does not.
"""
from __future__ import annotations

import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
PROTO_ROOT = REPO_ROOT / "protos"
STUB_ROOT = REPO_ROOT / "client"  # the stubs land in STUB_ROOT/matmap/v1


def proto_files() -> list[Path]:
    return sorted((PROTO_ROOT / "matmap" / "v1").glob("*.proto"))


def generate(out_dir: Path) -> list[Path]:
    """Run protoc (grpc_tools) on every .proto; returns the generated files."""
    from grpc_tools import protoc  # dev dependency, imported only here
    import importlib.resources

    out_dir.mkdir(parents=True, exist_ok=True)
    include = str(importlib.resources.files("grpc_tools") / "_proto")
    args = [
        "grpc_tools.protoc",
        f"-I{PROTO_ROOT}",
        f"-I{include}",
        f"--python_out={out_dir}",
        f"--pyi_out={out_dir}",
        f"--grpc_python_out={out_dir}",
        *[str(p.relative_to(PROTO_ROOT)) for p in proto_files()],
    ]
    if protoc.main(args) != 0:
        raise RuntimeError("protoc failed: " + " ".join(args))
    return sorted((out_dir / "matmap" / "v1").glob("*_pb2*.py*"))


def main() -> None:
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else STUB_ROOT
    for path in generate(out):
        print(path.relative_to(out))


if __name__ == "__main__":
    main()
