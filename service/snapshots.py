"""Snapshot storage for the mapping sessions: untrusted input, storage faults, crash leftovers.

Why its own module: the snapshot folder may be a volume shared by replicas, restored from a
backup or written by hand, so nothing read from it is trusted (docs/security.md "Snapshots are
untrusted input"):

- pointers (`latest/.../<session id>.json`) may only name a snapshot id (32 hex digits): a
  pointer like `../outside/evil` cannot make the server read outside the folder;
- every file is opened without following symlinks and its size is checked (fstat) before
  it is read: a map over `max_snapshot_bytes`, a metadata file over MAX_META_BYTES, a pointer
  over MAX_POINTER_BYTES is refused unread;
- every metadata field is type-checked, the map must have the recorded size and SHA-256, the
  saved config must pass this server's limits (voxel size, voxel cap, intrinsics) and agree
  with the map's own header (classes, voxel size, max_voxels, floor, confidence);
- every refusal is FAILED_PRECONDITION with a message naming the snapshot and the problem.

Writes are atomic (temporary file, fsync, rename, directory fsync); a storage failure becomes
FAILED_PRECONDITION (read-only / permission: an operator must fix the volume) or UNAVAILABLE
(full, I/O error: may pass), saying that the session itself is unchanged. Temporary files a
crash left behind are removed at start-up and by the sweeper once older than STALE_TMP_S (a
younger one may be another replica's save in progress).
"""
from __future__ import annotations

import dataclasses
import errno
import hashlib
import json
import logging
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np
from google.protobuf import json_format

from matmap.mapper.errors import SnapshotError
from matmap.mapper.io import fsync_dir as _fsync_dir  # noqa: F401 (service.lease uses it)
from matmap.mapper.io import read_bounded, write_file_synced
from matmap.mapper.io import write_atomic as _write_atomic
from matmap.v1 import mapping_pb2
from matmap.service import validation
from matmap.service.errors import FailedPrecondition, MatmapError, NotFound, Unavailable

log = logging.getLogger(__name__)

SNAPSHOT_ID_RE = re.compile(r"^[0-9a-f]{32}$")
SHA256_RE = re.compile(r"^[0-9a-f]{64}$")
MAX_POINTER_BYTES = 4096
MAX_META_BYTES = 4 << 20        # config + a 256-frame idempotency ledger is ~100 kB
STALE_TMP_S = 600.0             # a save never takes this long; younger temp files may be in progress
TMP_GLOB = ".*.tmp"
_READ_ONLY = {errno.EROFS, errno.EACCES, errno.EPERM}
_FULL = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}


@dataclass(frozen=True)
class SnapshotLimits:
    """What a snapshot may claim on this server (Settings: max_snapshot_bytes, default_max_voxels,
    max_pixels)."""

    max_bytes: int = 256 << 20
    max_voxels: Optional[int] = None
    max_pixels: Optional[int] = None


# ---------------------------------------------------------------------------------- writing
def storage_error(exc: OSError, what: str) -> MatmapError:
    """A storage OSError as the status a client can act on (the session is never changed by a failed save)."""
    reason = exc.strerror or type(exc).__name__
    where = exc.filename or "the snapshot folder"
    if exc.errno in _READ_ONLY:
        return FailedPrecondition(f"{what}: snapshot storage is not writable ({reason}: {where}); "
                                  "the session is unchanged and still open; an operator must fix snapshot_dir")
    if exc.errno in _FULL:
        return Unavailable(f"{what}: snapshot storage is full ({reason}: {where}); the session is unchanged "
                           "and still open; retry after space is freed")
    return Unavailable(f"{what}: snapshot storage failed ({reason}: {where}); the session is unchanged and still open")


def make_dirs(path: Path, what: str = "save") -> None:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise storage_error(exc, what) from exc


def write_atomic(path: Path, data: bytes, what: str = "save") -> None:
    """mapper.io.write_atomic (tmp file, fsync, rename, fsync the folder: a crash leaves the old
    file or the new one, never a torn one); storage failures become service errors here."""
    try:
        _write_atomic(path, data, write_file=lambda tmp, payload: _write_file(tmp, payload))
    except OSError as exc:
        raise storage_error(exc, what) from exc


def _write_file(tmp: Path, data: bytes) -> None:
    """Write and fsync one file (its own name here: the fault-injection tests replace it)."""
    write_file_synced(tmp, data)


def clean_temp_files(folder: Path, older_than_s: float = STALE_TMP_S) -> list[Path]:
    """Remove `.*.tmp` files (crash leftovers of write_atomic / mapper.persistence.save_map)
    under folder older than older_than_s; returns what was removed."""
    removed: list[Path] = []
    if not folder.is_dir():
        return removed
    cutoff = time.time() - older_than_s
    for path in folder.rglob(TMP_GLOB):
        try:
            if path.is_file() and not path.is_symlink() and path.stat().st_mtime < cutoff:
                path.unlink()
                removed.append(path)
        except OSError as exc:  # read-only folder, raced with another replica: not fatal
            log.warning("cannot remove a snapshot temp file", extra={"fields": {"path": str(path), "error": str(exc)}})
    if removed:
        log.info("removed snapshot temp files left by a crash", extra={"fields": {"count": len(removed),
                                                                                  "folder": str(folder)}})
    return removed


# ---------------------------------------------------------------------------------- reading
def _read(path: Path, limit: int, what: str) -> bytes:
    """Bounded, no-symlink read; SnapshotError -> FailedPrecondition, missing -> NotFound."""
    if not path.exists() and not path.is_symlink():
        raise NotFound(f"{what}: no such snapshot")
    try:
        return read_bounded(path, limit, what)
    except SnapshotError as exc:
        raise FailedPrecondition(str(exc)) from exc
    except OSError as exc:
        raise FailedPrecondition(f"{what}: unreadable ({exc.strerror or type(exc).__name__})") from exc


def read_pointer(path: Path, session_id: str) -> str:
    """The snapshot id a latest/ pointer names, validated (never a path)."""
    what = f"session_id {session_id}: snapshot pointer"
    if not path.exists() and not path.is_symlink():
        raise NotFound(f"session_id {session_id}: no snapshot of this session")
    data = _read(path, MAX_POINTER_BYTES, what)
    try:
        pointer = json.loads(data)
    except (ValueError, RecursionError) as exc:  # RecursionError: "[[[[..." nested past the stack
        raise FailedPrecondition(f"{what} is not JSON ({exc})") from None
    snapshot_id = pointer.get("snapshot_id") if isinstance(pointer, dict) else None
    if not isinstance(snapshot_id, str) or not SNAPSHOT_ID_RE.match(snapshot_id):
        raise FailedPrecondition(f"{what} names {str(snapshot_id)[:80]!r}, not a snapshot id (32 lowercase hex "
                                 "digits); refused, nothing outside the snapshot folder is read")
    return snapshot_id


def read_meta(path: Path, snapshot_id: str) -> dict:
    """The metadata of a snapshot, every field type-checked (FailedPrecondition names the field)."""
    what = f"snapshot_id {snapshot_id}"
    data = _read(path, MAX_META_BYTES, f"{what}: metadata")
    try:
        meta = json.loads(data)
    except (ValueError, RecursionError) as exc:
        raise FailedPrecondition(f"{what}: metadata is not JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise FailedPrecondition(f"{what}: metadata is not a JSON object")

    def bad(key: str, want: str) -> FailedPrecondition:
        return FailedPrecondition(f"{what}: metadata field {key} must be {want}, got {str(meta.get(key))[:80]!r}")

    if not isinstance(meta.get("owner"), str):
        raise bad("owner", "a string")
    if not isinstance(meta.get("session_id"), str) or not SNAPSHOT_ID_RE.match(meta["session_id"]):
        raise bad("session_id", "32 lowercase hex digits")
    if not isinstance(meta.get("config"), dict):
        raise bad("config", "an object")
    classes = meta.get("classes")
    if not isinstance(classes, list) or not all(isinstance(c, str) for c in classes):
        raise bad("classes", "a list of strings")
    for key in ("bytes", "frames_integrated", "frames_received"):
        value = meta.get(key, 0 if key != "bytes" else None)  # the counters default to 0
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
            raise bad(key, "an integer >= 0")
    if not isinstance(meta.get("sha256"), str) or not SHA256_RE.match(meta["sha256"]):
        raise bad("sha256", "64 lowercase hex digits")
    pose = meta.get("last_pose")
    if pose is not None:
        if not (isinstance(pose, list) and len(pose) == 16
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in pose)):
            raise bad("last_pose", "null or 16 numbers")
        from matmap.mapper.errors import BadGeometryError
        from matmap.mapper.geometry import check_pose
        try:
            check_pose(np.asarray(pose, np.float64).reshape(4, 4), "last_pose")
        except BadGeometryError as exc:
            raise FailedPrecondition(f"{what}: metadata {exc}") from None
    return meta


def read_map_bytes(path: Path, meta: dict, snapshot_id: str, limits: SnapshotLimits) -> bytes:
    """The map file: refused unread when its recorded or actual size is over the limit; then
    the recorded size and SHA-256 must match."""
    what = f"snapshot_id {snapshot_id}"
    if meta["bytes"] > limits.max_bytes:
        raise FailedPrecondition(f"{what}: the map is {meta['bytes']} bytes, over max_snapshot_bytes="
                                 f"{limits.max_bytes} (MATMAP_MAX_SNAPSHOT_BYTES); not read")
    data = _read(path, limits.max_bytes, f"{what}: map file")
    if len(data) != meta["bytes"]:
        raise FailedPrecondition(f"{what}: the map file has {len(data)} bytes, its metadata says {meta['bytes']} "
                                 "(truncated or replaced)")
    if hashlib.sha256(data).hexdigest() != meta["sha256"]:
        raise FailedPrecondition(f"{what}: checksum mismatch (corrupt snapshot)")
    return data


def session_config(meta: dict, snapshot_id: str, class_names: list[str],
                   limits: SnapshotLimits) -> mapping_pb2.SessionConfig:
    """The saved SessionConfig, re-validated against this server's limits (a snapshot saved
    with a bigger voxel cap, or edited, is refused)."""
    from matmap.service import validation
    what = f"snapshot_id {snapshot_id}"
    try:
        stored = json_format.ParseDict(meta["config"], mapping_pb2.SessionConfig())
    except (json_format.ParseError, TypeError, ValueError, RecursionError) as exc:
        raise FailedPrecondition(f"{what}: metadata config is not a SessionConfig ({str(exc)[:200]})") from None
    try:
        config = validation.session_config(stored, max_pixels=limits.max_pixels or 1 << 62,
                                           max_voxels_cap=limits.max_voxels or 1 << 62,
                                           num_classes=len(class_names))
    except Exception as exc:  # noqa: BLE001 - InvalidArgument or a mapper error: the snapshot's fault
        raise FailedPrecondition(f"{what}: its saved config is not valid on this server: {exc}") from None
    return config


def check_map_matches(voxel_map: Any, config: mapping_pb2.SessionConfig, snapshot_id: str,
                      class_names: list[str]) -> None:
    """The map's own header must agree with the saved config and this server's classes."""
    what = f"snapshot_id {snapshot_id}"
    # every MapConfig setting (the map's own header) against the one its metadata implies
    have, want = voxel_map.config, validation.map_config(config)
    checks = [("class_names", list(voxel_map.class_names), list(class_names))]
    checks += [(f.name, getattr(have, f.name), getattr(want, f.name)) for f in dataclasses.fields(want)]
    for name, have, want in checks:
        if have != want:
            raise FailedPrecondition(f"{what}: the map's header says {name} = {str(have)[:80]}, its metadata "
                                     f"{str(want)[:80]}; refused (inconsistent snapshot)")
