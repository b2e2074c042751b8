"""Map snapshots: one self-describing, checksummed binary file.

Layout: MAGIC (8 B) | version uint32 LE | header length uint32 LE | header JSON (UTF-8:
map settings and, per array, name/dtype/shape/offset/nbytes) | array payload | SHA-256 of
everything before it (32 B). Saving writes a temporary file in the same directory, fsyncs
and os.replace()s it, so a crash never leaves a half-written snapshot under the real name (at
most a `.<name>.*.tmp` file, which the service removes at start-up).

Loading treats the file as untrusted input: its size is checked before it is read
(read_bounded), then the checksum, then every header field against the data
(map_from_bytes); every refusal is a mapper.errors.SnapshotError naming the problem.
"""
from __future__ import annotations

import errno
import hashlib
import json
import os
import stat
import struct
import tempfile
from pathlib import Path

import numpy as np

from matmap.mapper.errors import SnapshotError  # noqa: F401 (re-exported: persistence.SnapshotError)

MAGIC = b"MATMAPVX"
FORMAT_VERSION = 1
_ARRAYS = ("slab_x", "slab_start", "yz", "logp", "color", "count")
MAX_HEADER_BYTES = 1 << 20       # the JSON header of a real map is ~1 kB
MAX_CLASSES = 256                # labels are uint8
_FIXED = len(MAGIC) + 8          # magic + version + header length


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


def map_from_bytes(data: bytes, *, max_voxels: int | None = None):
    """The map in a snapshot; SnapshotError for anything but a consistent map. Snapshots are
    untrusted input (a shared volume, a copied file): the checksum only proves the bytes are
    what some writer wrote, so every header field is also checked against the data (array
    names, dtypes, shapes, offsets, lengths, sorted unique keys) and, when given, the voxel
    count against `max_voxels` (the caller's limit, e.g. the server's cap)."""
    from matmap.mapper.voxel_map import SemanticVoxelMap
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
        for key in ("voxel_size_m", "probability_floor", "measurement_confidence", "log_range"):
            _number(header[key], key)
        header_max = header["max_voxels"]
        if header_max is not None and not (_is_int(header_max) and header_max > 0):
            raise SnapshotError(f"map snapshot header: max_voxels must be a positive integer or null, "
                                f"got {header_max!r}")
        if header["clearing_radius_m"] is not None:
            _number(header["clearing_radius_m"], "clearing_radius_m")
        if not (_is_int(header["frames"]) and header["frames"] >= 0):
            raise SnapshotError(f"map snapshot header: frames must be an integer >= 0, got {header['frames']!r}")
        vmap = SemanticVoxelMap(names, header["voxel_size_m"],
                                probability_floor=header["probability_floor"],
                                measurement_confidence=header["measurement_confidence"],
                                max_voxels=header_max, eviction=header["eviction"],
                                eviction_low_water=header.get("eviction_low_water", 0.9),
                                clearing_radius_m=header["clearing_radius_m"],
                                log_storage=header["log_storage"], log_range=header["log_range"])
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
    from matmap.mapper.voxel_store import X_OFFSET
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


def read_bounded(path: str | Path, max_bytes: int | None, what: str = "map snapshot") -> bytes:
    """The bytes of a regular file, refusing (SnapshotError) before reading when it is larger
    than max_bytes, and refusing symlinks (O_NOFOLLOW: a planted link cannot pull a file from
    outside the folder). The size comes from fstat of the opened file, so it cannot change
    between the check and the read; at most max_bytes + 1 bytes are ever read."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise SnapshotError(f"{what} {path} does not exist") from None
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise SnapshotError(f"{what} {path} is a symbolic link; refused") from None
        raise
    with os.fdopen(fd, "rb") as handle:
        info = os.fstat(handle.fileno())
        if not stat.S_ISREG(info.st_mode):
            raise SnapshotError(f"{what} {path} is not a regular file")
        if max_bytes is not None and info.st_size > max_bytes:
            raise SnapshotError(f"{what} {path.name} is {info.st_size} bytes, over the {max_bytes}-byte limit; "
                                f"not read")
        data = handle.read() if max_bytes is None else handle.read(max_bytes + 1)
    if max_bytes is not None and len(data) > max_bytes:
        raise SnapshotError(f"{what} {path.name} grew past the {max_bytes}-byte limit while read")
    return data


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


def load_map(path: str | Path, *, max_bytes: int | None = None, max_voxels: int | None = None):
    """Load a snapshot file; max_bytes is checked before reading, max_voxels after parsing the header."""
    path = Path(path)
    data = read_bounded(path, max_bytes)
    try:
        return map_from_bytes(data, max_voxels=max_voxels)
    except SnapshotError as exc:
        raise SnapshotError(f"{path}: {exc}") from None
