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
    np.maximum(p, np.float32(floor), out=p)
    return np.log(p, out=p)


def log_normalise(logp: np.ndarray) -> np.ndarray:
    """Normalised log-probabilities (rows log-sum-exp to 0), float32 [K,C].

    Works on the class-major transpose: numpy reduces a short contiguous row axis ~10x slower
    than it reduces across rows."""
    lt = np.ascontiguousarray(logp.T, dtype=np.float32)
    lt -= lt.max(axis=0)
    lt -= np.log(np.exp(lt).sum(axis=0))
    return lt.T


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
        if self.kind == "float32":
            return log_normalise(logp)
        rel = np.ascontiguousarray(logp.T, dtype=np.float32)  # [C,K]: fast reductions (see log_normalise)
        np.subtract(rel.max(axis=0), rel, out=rel)
        rel *= np.float32(1.0 / self.log_range)
        np.clip(rel, 0.0, 1.0, out=rel)
        # cube root via sqrt + table (np.cbrt is ~50x slower than np.sqrt here)
        np.sqrt(rel, out=rel)
        rel *= np.float32(_ENC_STEPS)
        rel += np.float32(0.5)
        # np.take: ~7x faster than fancy indexing a table here
        return np.ascontiguousarray(np.take(_ENC_LUT, rel.astype(np.intp)).T)

    def decode(self, stored: np.ndarray) -> np.ndarray:
        """float32 unnormalised log-probabilities [K,C] (normalised for float32 storage)."""
        if self.kind == "float32":
            return stored.astype(np.float32, copy=False)
        return np.take(_decode_lut(self.log_range), stored)


def _run_sorted_order(keys: np.ndarray) -> np.ndarray:
    """A stable argsort of keys that sorts runs of equal neighbours once (row-major pixels of
    one surface fall into the same voxel several pixels in a row, so this sorts ~3x fewer)."""
    n = keys.size
    brk = np.empty(n, bool)
    brk[:1] = True
    np.not_equal(keys[1:], keys[:-1], out=brk[1:])
    run_start = np.flatnonzero(brk)
    if run_start.size > n // 2:
        return np.argsort(keys, kind="stable")
    run_order = np.argsort(keys[run_start], kind="stable")
    lens = np.diff(np.r_[run_start, n])[run_order]
    starts = run_start[run_order]
    # expand each run [start, start + len) in the sorted run order
    offsets = np.repeat(starts - np.r_[0, np.cumsum(lens)[:-1]], lens)
    return offsets + np.arange(n, dtype=np.int64)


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
    class / reduceat cost 25-45 ms at 640x480 x 23 classes); scipy's CSR x dense kernel does
    the same sums in one pass (~5 ms).
    """
    from scipy import sparse

    n = keys.size
    order = _run_sorted_order(keys)
    ks = keys[order]
    new = np.empty(n, bool)
    new[:1] = True
    np.not_equal(ks[1:], ks[:-1], out=new[1:])
    starts = np.flatnonzero(new)
    v = starts.size
    indptr = np.empty(v + 1, np.int64)
    indptr[:v] = starts
    indptr[v] = n
    n_pix = np.diff(indptr).astype(np.float32)[:, None]
    ones = np.ones(n, np.float32)

    def seg_mean(table: np.ndarray, index: np.ndarray) -> np.ndarray:
        a = sparse.csr_matrix((ones, index[order], indptr), shape=(v, table.shape[0]))
        return np.asarray(a @ table, dtype=np.float32) / n_pix

    mean = seg_mean(np.ascontiguousarray(features, dtype=np.float32), feature_index)
    mean_color = None
    if colors_hwc is not None:
        mc = seg_mean(np.ascontiguousarray(colors_hwc, dtype=np.float32), color_index)
        mean_color = np.clip(np.rint(mc), 0, 255).astype(np.uint8)
    return ks[starts], order[starts], mean, mean_color
