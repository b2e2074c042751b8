"""Read a rerun recording back for tests (plain module, shared by tests/service and tests/devkit)."""
from __future__ import annotations

from rerun.chunk import RrdReader


def columns(path) -> dict[str, dict[str, list]]:
    """entity path -> component column -> values, over every chunk of the recording."""
    out: dict[str, dict[str, list]] = {}
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if ":" in name and name != "log_time":
                out.setdefault(chunk.entity_path, {}).setdefault(name, []).extend(batch.column(name).to_pylist())
    return out
