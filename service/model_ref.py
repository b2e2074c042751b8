"""Which model answered: the ModelRef every response carries (issue 15).

Why: a robot's log must say which model produced a label or a map without a second call.
id = the model's metadata "model_id" (else its arch), version = metadata "model_version" (else
the first 12 hex digits of the segmenter's sha256). `stamp` fills a response's `model` field
when it has one and it is unset (the service.rpc wrapper does it for every response).
"""
from __future__ import annotations

from matmap.v1 import types_pb2


def model_ref(engine) -> types_pb2.ModelRef:
    metadata = getattr(engine, "metadata", None) or {}
    sha = str(getattr(engine, "model_sha256", "") or "")
    return types_pb2.ModelRef(id=str(metadata.get("model_id") or getattr(engine, "arch", "") or "segmenter"),
                              version=str(metadata.get("model_version") or sha[:12]), sha256=sha)


def stamp(response, engine) -> None:
    """Set response.model (if the message has that field and it is unset; no engine: nothing)."""
    if engine is None or response is None or not hasattr(response, "DESCRIPTOR"):
        return
    if "model" in response.DESCRIPTOR.fields_by_name and not response.HasField("model"):
        response.model.CopyFrom(model_ref(engine))
