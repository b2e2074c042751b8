"""Mutation fuzzing of the snapshot loader (seeded, no server): random edits of the metadata
JSON and random byte edits of the map file (with its checksums recomputed, as an attacker who
writes the folder would) never end in anything but a domain error (a client-facing status),
and whatever loads is a consistent map."""
from __future__ import annotations

import hashlib
import json
import random

import numpy as np

from seam_helpers import INTRINSICS  # noqa: F401 (puts tests/service on the path)

from matmap.mapper.classes import MINC_CLASSES
from matmap.v1 import mapping_pb2
from matmap.service import validation
from matmap.client import intrinsics_message
from matmap.service.errors import domain_error
from matmap.service.sessions import SessionManager

VALUES = [None, True, -1, 0, 1, 2 ** 70, 1e308, float("nan"), "", "x" * 300, "../../etc/passwd", [], [1, 2],
          {}, {"a": 1}, [[[[]]]], "0" * 64, "0" * 32]


def _manager(folder) -> SessionManager:
    return SessionManager(list(MINC_CLASSES), max_sessions=4, session_ttl_s=3600, snapshot_dir=folder)


def _saved(manager) -> tuple[str, dict, bytes]:
    config = validation.session_config(mapping_pb2.SessionConfig(intrinsics=intrinsics_message(INTRINSICS),
                                                                 voxel_size_m=0.05),
                                       max_pixels=1 << 24, max_voxels_cap=2_000_000, num_classes=23)
    session = manager.create(config, "anonymous")
    rng = np.random.default_rng(0)
    session.voxel_map.integrate_points(rng.uniform(-1, 1, (3000, 3)),
                                       rng.dirichlet(np.ones(23), 3000).astype(np.float32))
    snapshot = manager.close(session.session_id, "anonymous", save=True)
    meta = json.loads((manager.snapshot_dir / f"{snapshot}.json").read_text())
    return snapshot, meta, (manager.snapshot_dir / f"{snapshot}.map").read_bytes()


def _mutate_json(rng: random.Random, value):
    """One random edit somewhere in a JSON value."""
    if isinstance(value, dict) and value and rng.random() < 0.8:
        key = rng.choice(sorted(value))
        value = dict(value)
        if rng.random() < 0.15:
            del value[key]
        else:
            value[key] = _mutate_json(rng, value[key])
        return value
    if isinstance(value, list) and value and rng.random() < 0.7:
        value = list(value)
        i = rng.randrange(len(value))
        value[i] = _mutate_json(rng, value[i])
        return value
    return rng.choice(VALUES)


def _load_outcome(manager, snapshot) -> str:
    try:
        session = manager.load(snapshot, "anonymous")
    except Exception as exc:  # noqa: BLE001 - classified below
        assert domain_error(exc) is not None, f"a bug-class error escaped: {type(exc).__name__}: {exc}"
        return type(domain_error(exc)).__name__
    store = session.voxel_map.store  # loaded: the store's invariants hold
    keys = (np.repeat(np.arange(store.slab_x.size, dtype=np.int64), np.diff(store.slab_start)) << 32) | store.yz
    assert np.all(np.diff(keys) > 0) and len(store) <= 2_000_000
    manager.close(session.session_id, "anonymous")
    return "loaded"


def test_mutated_snapshots_give_only_domain_errors(tmp_path):
    manager = _manager(tmp_path / "snapshots")
    snapshot, meta, data = _saved(manager)
    meta_path, map_path = (manager.snapshot_dir / f"{snapshot}.{ext}" for ext in ("json", "map"))
    rng = random.Random(13)
    outcomes: dict[str, int] = {}
    for i in range(400):
        edited_meta, edited = meta, bytearray(data)
        if i % 2:
            edited_meta = _mutate_json(rng, meta)
            if not isinstance(edited_meta, dict):
                edited_meta = {"value": edited_meta}
        else:
            for _ in range(rng.randint(1, 4)):  # byte edits inside the header or the payload
                edited[rng.randrange(8, len(edited) - 32)] = rng.randrange(256)
            body = bytes(edited[:-32])
            edited = bytearray(body + hashlib.sha256(body).digest())
            edited_meta = dict(meta, bytes=len(edited), sha256=hashlib.sha256(edited).hexdigest())
        meta_path.write_text(json.dumps(edited_meta))
        map_path.write_bytes(bytes(edited))
        outcome = _load_outcome(manager, snapshot)
        outcomes[outcome] = outcomes.get(outcome, 0) + 1
    assert outcomes.get("FailedPrecondition", 0) + outcomes.get("NotFound", 0) > 200, outcomes
    meta_path.write_text(json.dumps(meta))
    map_path.write_bytes(data)
    assert _load_outcome(manager, snapshot) == "loaded"
