"""Recursive Bayesian label fusion (paper eq. 5) in log space, and its compact encoding.

eq. 5: P(l | I_1..k) = P(l | I_1..k-1) P(l | I_k) / Z. In log space the update is an add and
Z is a log-sum-exp (or, for the quantised store, a subtraction of the maximum, which changes
only the unnormalised offset; posteriors are always recovered by a softmax).

Measurement model (Kimera-Semantics style): the frame's class probabilities p (one fused
measurement per voxel per frame: the mean over the pixels that fall into the voxel) are
mixed with uniform by the measurement confidence c, p' = c p + (1 - c) / C, and clamped to
at least `floor` (its normaliser cancels in eq. 5's Z). The floor bounds what one wrong frame
can do: a voxel's log-odds between two classes move by at most log(1/floor) per frame, so
later correct frames win it back.

Layout: a frame's probabilities arrive class-major ([C,h,w]); aggregation, measurement and
the codec all work class-major ([C,V]) so the per-frame path has no [C,P] -> [P,C] layout
change (aggregate_frame_planes; aggregate_frame keeps the row-major [N,C] path for point sets).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np


def measurement_log_likelihood(mean_probs: np.ndarray, *, confidence: float, floor: float) -> np.ndarray:
    """float32 [V,C] log of the mixed, floored measurement, up to a per-voxel constant.

    The per-voxel normaliser of the measurement cancels in eq. 5's /Z (the map renormalises
    every update), so it is not computed. mean_probs rows are means of softmax rows (sum 1).
    """
    c = mean_probs.shape[1]
    p = mean_probs.astype(np.float32, copy=True)
    if confidence != 1.0:
        p *= np.float32(confidence)
        p += np.float32((1.0 - confidence) / c)
    np.maximum(p, _row(floor, p.shape[1]), out=p)
    return np.log(p, out=p)


def _row(value: float, n: int) -> np.ndarray:
    """float32 [n] filled with value: np.maximum/np.minimum against a broadcast row are ~5x
    faster than against a scalar here (numpy's scalar path for them is not vectorised)."""
    return np.full(n, value, np.float32)


def measurement_log_likelihood_cm(mean_cm: np.ndarray, *, confidence: float, floor: float) -> np.ndarray:
    """measurement_log_likelihood on the class-major transpose, float32 [C,V], IN PLACE.

    The same float32 operations in the same order, so the result is bit-identical to
    measurement_log_likelihood(mean_cm.T).T; the class-major layout is the one the codec and
    the per-class segment sums work in (no transposes)."""
    c = mean_cm.shape[0]
    p = mean_cm
    if confidence != 1.0:
        p *= np.float32(confidence)
        p += np.float32((1.0 - confidence) / c)
    np.maximum(p, _row(floor, p.shape[1]), out=p)
    return np.log(p, out=p)


def log_normalise(logp: np.ndarray) -> np.ndarray:
    """Normalised log-probabilities (rows log-sum-exp to 0), float32 [K,C].

    Works on the class-major transpose: numpy reduces a short contiguous row axis ~10x slower
    than it reduces across rows."""
    return _log_normalise_cm(np.array(logp.T, dtype=np.float32, order="C")).T


def _log_normalise_cm(lt: np.ndarray) -> np.ndarray:
    """log_normalise on class-major float32 [C,K], in place."""
    lt -= lt.max(axis=0)
    lt -= np.log(np.exp(lt).sum(axis=0))
    return lt


def softmax_rows(logp: np.ndarray) -> np.ndarray:
    e = np.exp(logp - logp.max(axis=1, keepdims=True))
    e /= e.sum(axis=1, keepdims=True)
    return e.astype(np.float32, copy=False)


_ENC_STEPS = 16383
# s = sqrt(d / log_range) in [0, 1] -> round(255 * s^(2/3)) = round(255 * (d / log_range)^(1/3))
_ENC_LUT = np.rint(255.0 * (np.arange(_ENC_STEPS + 1) / _ENC_STEPS) ** (2.0 / 3.0)).astype(np.uint8)


@lru_cache(maxsize=4)
def _decode_lut(log_range: float) -> np.ndarray:
    q = np.arange(256, dtype=np.float64) / 255.0
    return (-log_range * q ** 3).astype(np.float32)


@dataclass(frozen=True)
class LogCodec:
    """How log-probabilities are stored per voxel.

    'uint8': the gap to the best class, d = max_l - l >= 0 nats, companded as
    q = round(255 * (d / log_range) ** (1/3)) (clipped to 255). The cube root spends the 256
    levels where argmax decisions are made, near the top (step ~0.009 nats at d = 0.1,
    ~0.47 nats at d = log_range = 40); a square-root or linear code agreed less often with
    float32 fusion on the synthetic benchmark. Beyond log_range a class is treated as
    log_range below the best, which only forgets evidence against already hopeless classes.
    'float32': normalised log-probs as is (the reference the quantised store is measured
    against).
    """

    kind: str = "uint8"
    log_range: float = 40.0

    def __post_init__(self) -> None:
        if self.kind not in ("uint8", "float32"):
            raise ValueError(f"log storage must be 'uint8' or 'float32', got {self.kind!r}")
        if not self.log_range > 0:
            raise ValueError(f"log_range must be > 0 nats, got {self.log_range!r}")

    @property
    def dtype(self) -> np.dtype:
        return np.dtype(np.uint8 if self.kind == "uint8" else np.float32)

    def encode(self, logp: np.ndarray) -> np.ndarray:
        """Stored form [K,C] of unnormalised log-probabilities float [K,C]."""
        return np.ascontiguousarray(self.encode_cm(np.array(logp.T, dtype=np.float32, order="C")).T)

    def decode(self, stored: np.ndarray) -> np.ndarray:
        """float32 unnormalised log-probabilities [K,C] (normalised for float32 storage)."""
        if self.kind == "float32":
            return stored.astype(np.float32, copy=False)
        return np.take(_decode_lut(self.log_range), stored)

    def encode_cm(self, lt: np.ndarray) -> np.ndarray:
        """Class-major encode: float32 C-contiguous [C,K] (overwritten) -> stored values [C,K]
        (the transpose of encode's [K,C]; bit-identical, same operations in the same order).
        numpy reduces across rows ~10x faster than along a short contiguous row axis."""
        if self.kind == "float32":
            return _log_normalise_cm(lt)
        rel = lt
        np.subtract(rel.max(axis=0), rel, out=rel)   # >= 0: max - l is exact for l <= max
        rel *= np.float32(1.0 / self.log_range)
        np.minimum(rel, _row(1.0, rel.shape[1]), out=rel)  # = clip(rel, 0, 1) for rel >= 0, one pass
        # cube root via sqrt + table: np.cbrt is far slower (docs/mapper.md, "uint8 codec")
        np.sqrt(rel, out=rel)
        rel *= np.float32(_ENC_STEPS)
        rel += np.float32(0.5)
        # np.take beats fancy indexing a table (docs/mapper.md, "uint8 codec"); int32 indices halve the traffic
        return np.take(_ENC_LUT, rel.astype(np.int32))

    def decode_cm(self, stored: np.ndarray) -> np.ndarray:
        """Class-major decode: stored [K,C] -> float32 C-contiguous [C,K] (decode(stored).T)."""
        if self.kind == "float32":
            return np.array(stored.T, dtype=np.float32, order="C")
        return np.take(_decode_lut(self.log_range), stored.T)


def _stable_argsort(keys: np.ndarray) -> np.ndarray:
    """np.argsort(keys, kind="stable") for int64 keys, int64 [N].

    When the key span leaves room, the position is packed into the low bits and the values
    are sorted instead (numpy's SIMD value sort beats its stable argsort ~1.5-3x here); the
    packed values are unique, so the order is exactly the stable one."""
    n = keys.size
    if n < 2:
        return np.arange(n, dtype=np.int64)
    lo = keys.min()
    shift = (n - 1).bit_length()
    if int(keys.max()) - int(lo) < (1 << (62 - shift)):
        packed = keys.astype(np.int64)             # a copy; int64 whatever the key dtype
        packed -= lo
        packed <<= shift
        packed |= np.arange(n, dtype=np.int64)
        packed.sort()
        packed &= (1 << shift) - 1
        return packed
    return np.argsort(keys, kind="stable")


def _sorted_segments(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Group equal keys: (order int64 [N] = np.argsort(keys, kind="stable"), sorted unique
    keys [V], segment bounds int64 [V+1] into the sorted order).

    Row-major pixels of one surface fall into the same voxel several pixels in a row, so only
    the runs of equal neighbours are sorted (~3x fewer keys) and the unique keys and segment
    bounds are found on the runs, then the runs are expanded back to pixels."""
    n = keys.size
    if n == 0:
        return np.zeros(0, np.int64), keys[:0].copy(), np.zeros(1, np.int64)
    brk = np.empty(n, bool)
    brk[0] = True
    np.not_equal(keys[1:], keys[:-1], out=brk[1:])
    run_start = np.flatnonzero(brk)
    r = run_start.size
    run_order = _stable_argsort(keys[run_start] if r < n else keys)
    run_keys = keys[run_start[run_order]] if r < n else keys[run_order]
    new = np.empty(r, bool)
    new[0] = True
    np.not_equal(run_keys[1:], run_keys[:-1], out=new[1:])
    seg_run = np.flatnonzero(new)
    if r == n:  # no runs: every key is its own run
        seg = np.empty(seg_run.size + 1, np.int64)
        seg[:-1] = seg_run
        seg[-1] = n
        return run_order, run_keys[seg_run], seg
    lens = np.diff(np.append(run_start, n))[run_order]
    run_first = np.zeros(r + 1, np.int64)        # position in the sorted order of each sorted run
    np.cumsum(lens, out=run_first[1:])
    seg = np.append(run_first[seg_run], n)
    # expand each run [start, start + len) in the sorted run order: order steps by 1 inside a run
    # and jumps to the next run's start at its first position (one cumsum; cheaper than
    # np.repeat + arange)
    starts = run_start[run_order]
    step = np.ones(n, np.int64)
    step[0] = starts[0]
    step[run_first[1:-1]] = starts[1:] - (starts[:-1] + lens[:-1] - 1)
    return np.cumsum(step, out=step), run_keys[seg_run], seg


def _run_sorted_order(keys: np.ndarray) -> np.ndarray:
    """A stable argsort of keys (see _sorted_segments)."""
    return _sorted_segments(keys)[0]


def aggregate_frame(keys: np.ndarray, features: np.ndarray, feature_index: np.ndarray,
                    colors_hwc: np.ndarray | None = None, color_index: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """One fused measurement per voxel per frame: the mean over the pixels in each voxel.

    keys int64 [N]: voxel sort key of each of the N valid pixels. features float32 [P,F]
    (row-major per-pixel class probabilities, e.g. probs [C,h,w] moved to [h*w,C]),
    feature_index int [N]: the features row each pixel reads. colors_hwc float32/uint8 [Q,3]
    and color_index [N] likewise for colour. Returns (sorted unique keys [V], index of the first
    pixel of each voxel into N [V], mean features float32 [V,F], mean colour uint8 [V,3]|None).

    Why a sparse matrix product: numpy has no fast segmented sum (np.add.at / bincount per
    class / reduceat were several times slower at 640x480 x 23 classes); scipy's CSR x dense
    kernel does the same sums in one pass (docs/mapper.md, "Measured"). For class-major [C,h,w] probabilities use
    aggregate_frame_planes (no layout change).
    """
    from scipy import sparse

    order, ukeys, seg = _sorted_segments(keys)
    n, v = keys.size, ukeys.size
    n_pix = np.diff(seg).astype(np.float32)[:, None]
    ones = np.ones(n, np.float32)

    def seg_mean(table: np.ndarray, index: np.ndarray) -> np.ndarray:
        a = sparse.csr_matrix((ones, index[order], seg), shape=(v, table.shape[0]))
        return np.asarray(a @ table, dtype=np.float32) / n_pix

    mean = seg_mean(np.ascontiguousarray(features, dtype=np.float32), feature_index)
    mean_color = None
    if colors_hwc is not None:
        mc = seg_mean(np.ascontiguousarray(colors_hwc, dtype=np.float32), color_index)
        mean_color = np.clip(np.rint(mc), 0, 255).astype(np.uint8)
    return ukeys, order[seg[:-1]], mean, mean_color


def _index32(index: np.ndarray, size: int) -> np.ndarray:
    """CSR column indices: int32 when the table fits (what scipy's kernels take without a cast)."""
    return index.astype(np.int32 if size < 2**31 else np.int64, copy=False)


def aggregate_frame_planes(keys: np.ndarray, planes: np.ndarray, plane_index: np.ndarray,
                           color_rows: np.ndarray | None = None, color_index: np.ndarray | None = None
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """aggregate_frame for class-major probabilities, without the [C,P] -> [P,C] layout change.

    keys int64 [N] (voxel sort key of each valid pixel), planes float32 C-contiguous [F,P]
    (probs [C,h,w] reshaped to [C,h*w]: no copy), plane_index int [N] (the planes column each
    pixel reads), color_rows float32 [Q,3] and color_index [N] (optional). Returns (sorted unique
    keys [V], mean features float32 C-contiguous [F,V] (class-major), mean colour uint8
    [V,3] | None). Same sums in the same order as aggregate_frame, so the means are equal.

    Why per-class products: moving 640x480x23 floats to rows (cv2.merge) cost, under load,
    more than the 23 CSR x vector products over the same pixels take; the
    class-major output is also the layout the measurement and the codec work in.
    """
    from scipy import sparse

    order, ukeys, seg = _sorted_segments(keys)
    v = ukeys.size
    n_pix = np.diff(seg).astype(np.float32)
    a = sparse.csr_matrix((np.ones(keys.size, np.float32), _index32(plane_index[order], planes.shape[1]),
                           _index32(seg, keys.size + 1)), shape=(v, planes.shape[1]))
    mean = np.empty((planes.shape[0], v), np.float32)
    for c in range(planes.shape[0]):
        mean[c] = a @ planes[c]
    mean /= n_pix
    mean_color = None
    if color_rows is not None:
        if color_index is not plane_index:
            a = sparse.csr_matrix((a.data, _index32(color_index[order], color_rows.shape[0]), a.indptr),
                                  shape=(v, color_rows.shape[0]))
        mc = np.asarray(a @ np.ascontiguousarray(color_rows, dtype=np.float32), dtype=np.float32)
        mc /= n_pix[:, None]
        mean_color = np.clip(np.rint(mc), 0, 255).astype(np.uint8)
    return ukeys, mean, mean_color
