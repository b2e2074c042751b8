"""Map snapshots: one self-describing, checksummed binary file.

Layout: MAGIC (8 B) | version uint32 LE | header length uint32 LE | header JSON (UTF-8:
class names, the map's MapConfig fields, frames and, per array, name/dtype/shape/offset/nbytes) | array payload | SHA-256 of
everything before it (32 B). Saving writes a temporary file in the same directory, fsyncs
and os.replace()s it, so a crash never leaves a half-written snapshot under the real name (at
most a `.<name>.*.tmp` file, which the service removes at start-up).

Loading treats the file as untrusted input: its size is checked before it is read
(mapper.io.read_bounded), then the checksum, then every header field against the data
(map_from_bytes); every refusal is a mapper.errors.SnapshotError naming the problem.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import struct
import typing
from pathlib import Path

import numpy as np

from matmap.mapper.config import MapConfig
from matmap.mapper.errors import SnapshotError  # noqa: F401 (re-exported: persistence.SnapshotError)
from matmap.mapper.io import read_bounded, write_atomic
from matmap.mapper.keys import X_OFFSET
from matmap.mapper.voxel_map import SemanticVoxelMap

MAGIC = b"MATMAPVX"
FORMAT_VERSION = 1
_ARRAYS = ("slab_x", "slab_start", "yz", "logp", "color", "count")
MAX_HEADER_BYTES = 1 << 20       # the JSON header of a real map is ~1 kB
MAX_CLASSES = 256                # labels are uint8
_FIXED = len(MAGIC) + 8          # magic + version + header length


def map_to_bytes(vmap: SemanticVoxelMap) -> bytes:
    """The snapshot of a map (layout in the module docstring)."""
    store = vmap.store
    arrays = {name: np.ascontiguousarray(getattr(store, name)) for name in _ARRAYS}
    # the map's settings are its MapConfig, written whole (a new setting is saved without edits here)
    header = {"class_names": list(vmap.class_names), **vmap.config.to_dict(), "frames": vmap.frames, "arrays": []}
    offset = 0
    for name, a in arrays.items():
        header["arrays"].append({"name": name, "dtype": a.dtype.str, "shape": list(a.shape),
                                 "offset": offset, "nbytes": a.nbytes})
        offset += a.nbytes
    hdr = json.dumps(header, separators=(",", ":")).encode()
    body = b"".join([MAGIC, struct.pack("<II", FORMAT_VERSION, len(hdr)), hdr,
                     *(a.tobytes() for a in arrays.values())])
    return body + hashlib.sha256(body).digest()


def map_from_bytes(data: bytes, *, max_voxels: int | None = None):
    """The map in a snapshot; SnapshotError for anything but a consistent map. Snapshots are
    untrusted input (a shared volume, a copied file): the checksum only proves the bytes are
    what some writer wrote, so every header field is also checked against the data (array
    names, dtypes, shapes, offsets, lengths, sorted unique keys) and, when given, the voxel
    count against `max_voxels` (the caller's limit, e.g. the server's cap)."""
    data = bytes(data) if not isinstance(data, bytes) else data
    if len(data) < len(MAGIC) or data[:len(MAGIC)] != MAGIC:
        raise SnapshotError("not a matmap map snapshot (bad magic bytes; is this the right file?)")
    if len(data) < _FIXED + 32:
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
    if hdr_len > min(MAX_HEADER_BYTES, len(body) - _FIXED):
        raise SnapshotError(f"map snapshot header length {hdr_len} exceeds the file or the "
                            f"{MAX_HEADER_BYTES}-byte header limit")
    try:
        header = json.loads(body[_FIXED:_FIXED + hdr_len].decode())
        if not isinstance(header, dict):
            raise SnapshotError("map snapshot header is not a JSON object")
        names = header["class_names"]
        if not (isinstance(names, list) and 2 <= len(names) <= MAX_CLASSES
                and all(isinstance(n, str) for n in names)):
            raise SnapshotError(f"map snapshot header: class_names must be 2..{MAX_CLASSES} strings")
        if not (_is_int(header["frames"]) and header["frames"] >= 0):
            raise SnapshotError(f"map snapshot header: frames must be an integer >= 0, got {header['frames']!r}")
        # the settings: MapConfig's fields, each type-checked (missing ones, from older
        # snapshots, take the default); the map's constructor then checks their ranges
        vmap = SemanticVoxelMap.from_config(names, _map_config(header))
        arrays = _arrays(header["arrays"], memoryview(body)[_FIXED + hdr_len:], vmap)
        _check_consistent(arrays, vmap)
    except SnapshotError:
        raise
    except (KeyError, ValueError, TypeError, OverflowError, UnicodeDecodeError, RecursionError) as exc:
        raise SnapshotError(f"map snapshot header is invalid: {type(exc).__name__}: {exc}") from None
    voxels = int(arrays["yz"].shape[0])
    for limit, what in ((vmap.max_voxels, "its own max_voxels"), (max_voxels, "this reader's limit")):
        if limit is not None and voxels > limit:
            raise SnapshotError(f"map snapshot holds {voxels} voxels, more than {what} ({limit})")
    for name, a in arrays.items():
        setattr(vmap.store, name, a)
    vmap.store.rebuild_blocks()
    vmap.frames = int(header["frames"])
    return vmap


_HINTS = typing.get_type_hints(MapConfig)


def _map_config(header: dict) -> MapConfig:
    """MapConfig of a snapshot header, every present field of the right JSON type."""
    values = {}
    for f in dataclasses.fields(MapConfig):
        if f.name not in header:
            continue
        value, hint = header[f.name], _HINTS[f.name]
        args = set(typing.get_args(hint)) or {hint}
        if value is None and type(None) in args:
            values[f.name] = None
        elif float in args:
            values[f.name] = _number(value, f.name)
        elif int in args:
            if not (_is_int(value) and value > 0):
                raise SnapshotError(f"map snapshot header: {f.name} must be a positive integer or null, got {value!r}")
            values[f.name] = value
        elif str in args:
            if not isinstance(value, str):
                raise SnapshotError(f"map snapshot header: {f.name} must be a string, got {value!r}")
            values[f.name] = value
        else:  # pragma: no cover - a MapConfig field of a type this reader does not know
            raise SnapshotError(f"map snapshot header: {f.name} has an unsupported type")
    return MapConfig(**values)


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _number(value, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise SnapshotError(f"map snapshot header: {key} must be a finite number, got {value!r}")
    return float(value)


def _expected_dtypes(vmap) -> dict:
    return {"slab_x": np.dtype("<i4"), "slab_start": np.dtype("<i8"), "yz": np.dtype("<u4"),
            "logp": vmap.codec.dtype.newbyteorder("<"), "color": np.dtype("u1"), "count": np.dtype("u1")}


def _arrays(specs, payload: memoryview, vmap) -> dict:
    """The arrays the header describes, each checked: known name, once, the expected dtype,
    nbytes = prod(shape) x itemsize, laid end to end over exactly the whole payload."""
    if not isinstance(specs, list) or len(specs) != len(_ARRAYS):
        raise SnapshotError(f"map snapshot header: arrays must list exactly {list(_ARRAYS)}")
    want = _expected_dtypes(vmap)
    arrays, offset = {}, 0
    for spec in specs:
        name = spec["name"] if isinstance(spec, dict) else None
        if name not in want or name in arrays:
            raise SnapshotError(f"map snapshot header: unexpected or repeated array {name!r}")
        dtype = np.dtype(spec["dtype"])
        shape = spec["shape"]
        if dtype != want[name]:
            raise SnapshotError(f"map snapshot array {name}: dtype {dtype.str}, expected {want[name].str}")
        if not (isinstance(shape, list) and 1 <= len(shape) <= 2 and all(_is_int(d) and d >= 0 for d in shape)):
            raise SnapshotError(f"map snapshot array {name}: invalid shape {shape!r}")
        nbytes = int(np.prod(shape, dtype=object)) * dtype.itemsize
        if spec["nbytes"] != nbytes or spec["offset"] != offset:
            raise SnapshotError(f"map snapshot array {name}: nbytes/offset {spec['nbytes']}/{spec['offset']} do "
                                f"not match its shape {shape} ({nbytes} bytes at {offset})")
        if offset + nbytes > len(payload):
            raise SnapshotError(f"map snapshot array {name} ends at byte {offset + nbytes} of a "
                                f"{len(payload)}-byte payload (truncated or lying header)")
        arrays[name] = np.frombuffer(payload[offset:offset + nbytes], dtype=dtype).reshape(shape).copy()
        offset += nbytes
    if offset != len(payload):
        raise SnapshotError(f"map snapshot payload has {len(payload) - offset} bytes the header does not describe")
    return arrays


def _check_consistent(arrays: dict, vmap) -> None:
    """Shapes agree, slabs are strictly increasing x within the store's range and partition
    the voxels, keys are strictly increasing within each slab (the store's sorted invariant),
    observation counts >= 1, float32 log-probabilities finite."""
    m = arrays["yz"].shape[0]
    s = arrays["slab_x"].shape[0]
    ok = (arrays["yz"].ndim == 1 and arrays["slab_x"].ndim == 1
          and arrays["logp"].shape == (m, vmap.num_classes) and arrays["color"].shape == (m, 3)
          and arrays["count"].shape == (m,) and arrays["slab_start"].shape == (s + 1,))
    if not ok:
        raise SnapshotError("map snapshot arrays have inconsistent shapes")
    slab_x, slab_start = arrays["slab_x"], arrays["slab_start"]
    if slab_start[0] != 0 or slab_start[-1] != m or (s and np.any(np.diff(slab_start) <= 0)):
        raise SnapshotError("map snapshot slab_start does not partition the voxels into non-empty slabs")
    if s and (np.any(np.diff(slab_x.astype(np.int64)) <= 0) or slab_x.min() < -X_OFFSET or slab_x.max() >= X_OFFSET):
        raise SnapshotError("map snapshot slab_x is not strictly increasing within the key range")
    if m:
        rank = np.repeat(np.arange(s, dtype=np.int64), np.diff(slab_start))
        if np.any(np.diff((rank << 32) | arrays["yz"].astype(np.int64)) <= 0):
            raise SnapshotError("map snapshot voxel keys are not strictly increasing (unsorted or duplicate voxels)")
        if np.any(arrays["count"] == 0):
            raise SnapshotError("map snapshot has voxels with 0 observations")
        if vmap.codec.kind == "float32" and not np.all(np.isfinite(arrays["logp"])):
            raise SnapshotError("map snapshot log-probabilities contain NaN or inf")


def save_map(vmap: SemanticVoxelMap, path: str | Path) -> None:
    """The snapshot, written atomically (mapper.io.write_atomic)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, map_to_bytes(vmap))


def load_map(path: str | Path, *, max_bytes: int | None = None, max_voxels: int | None = None):
    """Load a snapshot file; max_bytes is checked before reading, max_voxels after parsing the header."""
    path = Path(path)
    data = read_bounded(path, max_bytes)
    try:
        return map_from_bytes(data, max_voxels=max_voxels)
    except SnapshotError as exc:
        raise SnapshotError(f"{path}: {exc}") from None
