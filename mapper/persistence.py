"""Map snapshots: one self-describing, checksummed binary file.

Layout: MAGIC (8 B) | version uint32 LE | header length uint32 LE | header JSON (UTF-8:
map settings and, per array, name/dtype/shape/offset/nbytes) | array payload | SHA-256 of
everything before it (32 B). Saving writes a temporary file in the same directory, fsyncs
and os.replace()s it, so a crash never leaves a half-written snapshot under the real name.
"""
from __future__ import annotations

import hashlib
import json
import os
import struct
import tempfile
from pathlib import Path

import numpy as np

MAGIC = b"MATMAPVX"
FORMAT_VERSION = 1
_ARRAYS = ("slab_x", "slab_start", "yz", "logp", "color", "count")


class SnapshotError(ValueError):
    """A snapshot that is corrupt, truncated, foreign or from a newer matmap."""


def map_to_bytes(vmap) -> bytes:
    store = vmap.store
    arrays = {name: np.ascontiguousarray(getattr(store, name)) for name in _ARRAYS}
    header = {
        "class_names": list(vmap.class_names),
        "voxel_size_m": vmap.voxel_size_m,
        "probability_floor": vmap.probability_floor,
        "measurement_confidence": vmap.measurement_confidence,
        "max_voxels": vmap.max_voxels,
        "eviction": vmap.eviction,
        "eviction_low_water": vmap.eviction_low_water,
        "clearing_radius_m": vmap.clearing_radius_m,
        "log_storage": vmap.codec.kind,
        "log_range": vmap.codec.log_range,
        "frames": vmap.frames,
        "arrays": [],
    }
    offset = 0
    for name, a in arrays.items():
        header["arrays"].append({"name": name, "dtype": a.dtype.str, "shape": list(a.shape),
                                 "offset": offset, "nbytes": a.nbytes})
        offset += a.nbytes
    hdr = json.dumps(header, separators=(",", ":")).encode()
    body = b"".join([MAGIC, struct.pack("<II", FORMAT_VERSION, len(hdr)), hdr,
                     *(a.tobytes() for a in arrays.values())])
    return body + hashlib.sha256(body).digest()


def map_from_bytes(data: bytes):
    from mapper.voxel_map import SemanticVoxelMap
    data = bytes(data) if not isinstance(data, bytes) else data
    if len(data) < len(MAGIC) or data[:len(MAGIC)] != MAGIC:
        raise SnapshotError("not a matmap map snapshot (bad magic bytes; is this the right file?)")
    if len(data) < len(MAGIC) + 8 + 32:
        raise SnapshotError("map snapshot is truncated (shorter than its fixed header)")
    version, hdr_len = struct.unpack_from("<II", data, len(MAGIC))
    if version > FORMAT_VERSION:
        raise SnapshotError(f"map snapshot format version {version} is newer than this matmap "
                            f"supports ({FORMAT_VERSION}); upgrade matmap to read it")
    if version < 1:
        raise SnapshotError(f"map snapshot has invalid format version {version}")
    body, digest = data[:-32], data[-32:]
    if hashlib.sha256(body).digest() != digest:
        raise SnapshotError("map snapshot is corrupt or truncated (SHA-256 checksum mismatch)")
    start = len(MAGIC) + 8
    try:
        header = json.loads(body[start:start + hdr_len].decode())
        payload = memoryview(body)[start + hdr_len:]
        vmap = SemanticVoxelMap(header["class_names"], header["voxel_size_m"],
                                probability_floor=header["probability_floor"],
                                measurement_confidence=header["measurement_confidence"],
                                max_voxels=header["max_voxels"], eviction=header["eviction"],
                                eviction_low_water=header.get("eviction_low_water", 0.9),
                                clearing_radius_m=header["clearing_radius_m"],
                                log_storage=header["log_storage"], log_range=header["log_range"])
        arrays = {}
        for spec in header["arrays"]:
            a = np.frombuffer(payload[spec["offset"]:spec["offset"] + spec["nbytes"]],
                              dtype=np.dtype(spec["dtype"])).reshape(spec["shape"]).copy()
            arrays[spec["name"]] = a
        missing = set(_ARRAYS) - set(arrays)
        if missing:
            raise SnapshotError(f"map snapshot lacks arrays {sorted(missing)}")
        _check_consistent(arrays, vmap)
    except SnapshotError:
        raise
    except (KeyError, ValueError, TypeError, UnicodeDecodeError) as exc:
        raise SnapshotError(f"map snapshot header is invalid: {exc}") from None
    for name, a in arrays.items():
        setattr(vmap.store, name, a)
    vmap.store.rebuild_blocks()
    vmap.frames = int(header["frames"])
    return vmap


def _check_consistent(arrays: dict, vmap) -> None:
    m = arrays["yz"].shape[0]
    s = arrays["slab_x"].shape[0]
    ok = (arrays["logp"].shape == (m, vmap.num_classes) and arrays["logp"].dtype == vmap.codec.dtype
          and arrays["color"].shape == (m, 3) and arrays["count"].shape == (m,)
          and arrays["slab_start"].shape == (s + 1,) and (s == 0 or int(arrays["slab_start"][-1]) == m))
    if not ok:
        raise SnapshotError("map snapshot arrays have inconsistent shapes")


def save_map(vmap, path: str | Path) -> None:
    path = Path(path)
    data = map_to_bytes(vmap)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def load_map(path: str | Path):
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise SnapshotError(f"map snapshot {path} does not exist") from None
    try:
        return map_from_bytes(data)
    except SnapshotError as exc:
        raise SnapshotError(f"{path}: {exc}") from None
