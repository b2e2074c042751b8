"""Compiled (numba) kernels for SemanticVoxelMap.integrate_frame's per-frame path.

Why: the numpy path (fusion.aggregate_frame_planes + the class-major codec: a sort of all
pixels, 23 CSR x vector products, ~10 whole-array numpy passes, one thread) was slower than
Open3D's two-threaded TSDF integrate of the same frame (measured: docs/mapper.md). These kernels do the same float32 operations
in the same order, in a few passes over the pixels:

1. `_pixel_keys` (parallel over image rows, branch-free so the row loop vectorises): valid
   depth pixels on the stride grid -> world voxel sort keys int64 [G] (-1 = invalid pixel),
   the exact float32 arithmetic of voxel_map._world_voxel_keys (no FMA contraction: fastmath
   is off everywhere here);
2. `_assign_voxels` (parallel over hash partitions of the keys): per-frame open-addressing
   hash tables -> voxel id per pixel int32 [G] and the unique keys (only the V unique keys
   are sorted later, never the N pixels);
3. `_voxel_sums` (parallel over passes of 8 classes, the colour walk beside them): per-voxel
   sums of the class probabilities (nearest probs pixel) and colours in one raster walk per
   pass, each voxel adding its pixels in pixel order from 0 as scipy's CSR product does in
   the reference (bit-identical sums), its running sums held in registers while consecutive
   pixels stay in it;
4. `_voxel_measurements` (parallel over voxels): the mean, confidence mix, floor and log,
   rows written in sorted-key order;
5. `_find_sorted` (parallel over key ranges) finds each voxel in the store (`_find_range`:
   the sorted keys walk the store forwards, one slab lookup per x, each yz search from the
   previous key's place); `_apply_uint8` / `_apply_float32` (parallel over voxels) update existing voxels in place (decode, add,
   re-encode with the same LogCodec arithmetic, colour running mean, count) and encode the
   new voxels' rows; new voxels go in through VoxelStore.insert (a sorted merge; its block
   copies are mapper.store_merge).

The only result differences from the numpy reference are the float32 log/exp (libm here,
numpy's SIMD routines there): up to 3 ulp apart (measured), which changes a uint8 code by at most one step on a
tiny fraction of values (tests/mapper/test_compiled_integrate.py measures it).

Threads: numba's pool, sized per call from mapper.threads.mapper_threads(): the MATMAP_MAPPER_THREADS
environment variable (or SemanticVoxelMap(threads=...)), else the CPUs this process may run
on (mapper.threads.usable_cpus: affinity and cgroup CPU quota), capped at numba's pool
size (NUMBA_NUM_THREADS). numba schedules prange statically: on a machine shared with other
busy processes one slow thread holds up each parallel pass, so there 2 threads gain little
over 1 (measured in docs/mapper.md). Kernel calls are serialised by a module lock (numba's
fallback 'workqueue' threading layer aborts the process on concurrent launches).
JIT: `cache=True` writes compiled code next to this file, or to $NUMBA_CACHE_DIR, or (read-only
install) to <tmp>/matmap-numba-cache; call mapper.voxel_map.warm_up_kernels() once at start-up so the first frame
does not pay the compile (times in docs/mapper.md, "Measured"). The image ships a
built cache (mapper/kernel_cache.py, MATMAP_NUMBA_CACHE_SEED) that is copied in at import.
"""
from __future__ import annotations

import threading
from functools import lru_cache

import numba
import numpy as np
from numba import njit, prange

from matmap.mapper import numba_env  # noqa: F401 (numba configured before any kernel is defined)
from matmap.mapper.errors import OutOfRangeError
from matmap.mapper.fusion import _ENC_LUT, _decode_lut
from matmap.mapper.keys import COORD_MAX, COORD_MIN, X_OFFSET, YZ_BITS
from matmap.mapper.voxel_store import COUNT_MAX

_LOCK = threading.Lock()


# ---------------------------------------------------------------------------------- 1. keys
@njit(cache=True, parallel=True)
def _pixel_keys(depth, x_n, y_n, stride, dmin, dmax, coef, keys):
    """depth [H,W] (float32/64), rays x_n/y_n float32 [H*W], coef float32 [12] (rows of
    [R | t] / voxel size, each rounded to float32 as the reference does) -> keys int64 [gh*gw]
    (-1 where invalid). Returns out-of-range counts per axis int64 [3] (the caller raises).
    Branch-free per pixel (an invalid pixel computes a dummy key that is then replaced by -1),
    so the row loop vectorises."""
    h, w = depth.shape
    gh = (h + stride - 1) // stride
    gw = (w + stride - 1) // stride
    bad = np.zeros((gh, 3), np.int64)
    x_lo = np.float32(-X_OFFSET)
    x_hi = np.float32(X_OFFSET - 1)
    c_lo = np.float32(COORD_MIN)
    c_hi = np.float32(COORD_MAX)
    c0, c1, c2, c3 = coef[0], coef[1], coef[2], coef[3]
    c4, c5, c6, c7 = coef[4], coef[5], coef[6], coef[7]
    c8, c9, c10, c11 = coef[8], coef[9], coef[10], coef[11]
    for gr in prange(gh):
        r = gr * stride
        bx = by = bz = 0
        for gc in range(gw):
            c = gc * stride
            d = depth[r, c]
            valid = (d >= dmin) & (d <= dmax)   # NaN compares False: invalid
            z = np.float32(d) if valid else np.float32(0.0)
            p = r * w + c
            px = x_n[p] * z
            py = y_n[p] * z
            fx = np.floor(px * c0 + py * c1 + z * c2 + c3)
            fy = np.floor(px * c4 + py * c5 + z * c6 + c7)
            fz = np.floor(px * c8 + py * c9 + z * c10 + c11)
            out_x = (fx < x_lo) | (fx > x_hi)
            out_y = (fy < c_lo) | (fy > c_hi)
            out_z = (fz < c_lo) | (fz > c_hi)
            bx += np.int64(valid & out_x)
            by += np.int64(valid & out_y)
            bz += np.int64(valid & out_z)
            ok = valid & ~(out_x | out_y | out_z)
            kx = np.int64(np.int32(fx if ok else np.float32(0.0))) + X_OFFSET
            ky = np.int64(np.int32(fy if ok else np.float32(0.0))) - COORD_MIN
            kz = np.int64(np.int32(fz if ok else np.float32(0.0))) - COORD_MIN
            key = (kx << 32) | (ky << YZ_BITS) | kz
            keys[gr * gw + gc] = key if ok else np.int64(-1)
        bad[gr, 0] = bx
        bad[gr, 1] = by
        bad[gr, 2] = bz
    return bad.sum(axis=0)


# ---------------------------------------------------------------------------------- 2. hash
@njit(cache=True)
def _hash_slot(key, mask):
    return np.int64((np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(20)) & mask


@njit(cache=True, inline="always")
def _owner(key, parts):
    """Which of `parts` hash partitions a key belongs to (multiply-shift, no division; a
    different multiplier from _hash_slot, so a partition still spreads over its whole table)."""
    h = (np.uint64(key) * np.uint64(0xC2B2AE3D27D4EB4F)) >> np.uint64(32)
    return np.int64((h * np.uint64(parts)) >> np.uint64(32))


@njit(cache=True)
def _assign_part(keys, gw, capacity, part, parts, bits, slot, ukeys, count):
    """The voxels of one hash partition: for each valid pixel whose key it owns, slot[g] =
    (local voxel id << bits) | part; ukeys / count [G] receive the partition's unique keys in
    first-seen order and their pixel counts. Returns the partition's number of voxels.
    capacity: initial power-of-2 table size (grown x2 when half full). A pixel usually shares
    its voxel with the pixel before it or the one above it: both are checked before the table."""
    table_k = np.full(capacity, -1, np.int64)
    table_v = np.empty(capacity, np.int32)
    mask = capacity - 1
    v = 0
    prev_key = np.int64(-1)
    prev_slot = np.int32(-1)
    for g in range(keys.size):
        k = keys[g]
        if k < 0:
            if part == 0:
                slot[g] = -1
            continue
        if k == prev_key:
            slot[g] = prev_slot
            count[prev_slot >> bits] += 1
            continue
        if parts > 1 and _owner(k, parts) != part:   # another thread's key
            continue
        if g >= gw and keys[g - gw] == k:      # same key above: this partition set its slot
            s = slot[g - gw]
        else:
            i = _hash_slot(k, mask)
            while True:
                tk = table_k[i]
                if tk == k:
                    s = table_v[i]
                    break
                if tk < 0:
                    s = np.int32((v << bits) | part)
                    table_k[i] = k
                    table_v[i] = s
                    ukeys[v] = k
                    count[v] = 0
                    v += 1
                    if 2 * v > capacity:         # rehash into a table twice the size
                        capacity *= 2
                        mask = capacity - 1
                        table_k = np.full(capacity, -1, np.int64)
                        table_v = np.empty(capacity, np.int32)
                        for u in range(v):
                            j = _hash_slot(ukeys[u], mask)
                            while table_k[j] >= 0:
                                j = (j + 1) & mask
                            table_k[j] = ukeys[u]
                            table_v[j] = np.int32((u << bits) | part)
                    break
                i = (i + 1) & mask
        slot[g] = s
        count[s >> bits] += 1
        prev_key = k
        prev_slot = s
    return v


@njit(cache=True, parallel=True)
def _assign_voxels(keys, gw, capacity, parts):
    """keys int64 [G] (-1 invalid; grid rows of gw pixels) -> (voxel int32 [G]: the pixel's
    voxel id, -1 invalid; unique keys int64 [V] (partition by partition, each in first-seen
    order); pixels per voxel int32 [V]; first voxel id of each partition int64 [parts+1]).
    The keys are split into `parts` hash partitions, one thread each: every thread reads all
    keys and keeps its own, so no table is shared. While they run, slot[g] holds (local id
    << bits) | partition; one last pass turns it into the voxel id off[partition] + local id."""
    g_total = keys.size
    bits = 0
    while (1 << bits) < parts:
        bits += 1
    slot = np.empty(g_total, np.int32)
    uk = np.empty((parts, g_total), np.int64)
    cnt = np.empty((parts, g_total), np.int32)
    nv = np.zeros(parts, np.int64)
    for t in prange(parts):
        nv[t] = _assign_part(keys, gw, capacity, t, parts, bits, slot, uk[t], cnt[t])
    off = np.zeros(parts + 1, np.int64)
    for t in range(parts):
        off[t + 1] = off[t] + nv[t]
    ukeys = np.empty(off[parts], np.int64)
    count = np.empty(off[parts], np.int32)
    for t in range(parts):
        ukeys[off[t]:off[t + 1]] = uk[t, :nv[t]]
        count[off[t]:off[t + 1]] = cnt[t, :nv[t]]
    if parts > 1:
        pmask = (1 << bits) - 1
        chunk = (g_total + parts - 1) // parts
        for t in prange(parts):
            for g in range(t * chunk, min(g_total, (t + 1) * chunk)):
                s = slot[g]
                if s >= 0:
                    slot[g] = np.int32(off[s & pmask] + (s >> bits))
    return slot, ukeys, count, off


# ---------------------------------------------------------------------------------- 3. sums
@njit(cache=True, parallel=True)
def _voxel_sums(voxel, nv, gh, gw, stride, row_map, col_map, pw, planes, color, w,
                pass_k0, pass_k1, worker_pass, color_worker):
    """Per-voxel sums over the frame's pixels, in one raster walk per pass of <= 8 classes:
    (acc float32 [P, V, 8]: pass p's classes pass_k0[p]..pass_k1[p]-1 in lanes 0.., the rest
    scratch; colour sums float32 [V, 4] (channel 3 unused)). voxel int32 [gh*gw]: each grid
    pixel's voxel id from _assign_voxels (-1 invalid), nv voxels. worker_pass int64 [T+1]: the
    passes of each thread (CSR);
    thread color_worker (-1: none) also sums the colours (uint8 [H*W*3] flat).

    Each voxel adds its pixels in pixel order starting from 0, what scipy's CSR x vector
    product does in the reference (bit-identical sums). The walk is in raster order (each
    plane read as a stream); a voxel's running sums stay in registers while consecutive pixels
    fall into it (~3.6 on average), so only a change of voxel goes through memory. One pass
    per 8 classes: 8 independent add chains per pixel, which is what the registers hold."""
    acc = np.zeros((pass_k0.size, nv, 8), np.float32)
    csum = np.zeros((nv, 4), np.float32)
    flat = planes.reshape(planes.size)
    plane_size = np.uint64(planes.shape[1])
    for wk in prange(worker_pass.size - 1):
        cols = np.empty(gw, np.uint64)
        for gc in range(gw):
            cols[gc] = np.uint64(col_map[gc * stride])
        for p in range(worker_pass[wk], worker_pass[wk + 1]):
            # lanes past the pass's last class repeat it into scratch lanes (never read)
            k0, last = pass_k0[p], pass_k1[p] - 1
            o0 = np.uint64(k0) * plane_size
            o1 = np.uint64(min(k0 + 1, last)) * plane_size
            o2 = np.uint64(min(k0 + 2, last)) * plane_size
            o3 = np.uint64(min(k0 + 3, last)) * plane_size
            o4 = np.uint64(min(k0 + 4, last)) * plane_size
            o5 = np.uint64(min(k0 + 5, last)) * plane_size
            o6 = np.uint64(min(k0 + 6, last)) * plane_size
            o7 = np.uint64(min(k0 + 7, last)) * plane_size
            a = acc[p]
            prev = -1
            s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = np.float32(0.0)
            for gr in range(gh):
                prow = np.uint64(row_map[gr * stride] * pw)
                grow = gr * gw
                for gc in range(gw):
                    v = voxel[grow + gc]
                    if v < 0:
                        continue
                    if v != prev:
                        if prev >= 0:
                            a[prev, 0], a[prev, 1], a[prev, 2], a[prev, 3] = s0, s1, s2, s3
                            a[prev, 4], a[prev, 5], a[prev, 6], a[prev, 7] = s4, s5, s6, s7
                        s0, s1, s2, s3 = a[v, 0], a[v, 1], a[v, 2], a[v, 3]
                        s4, s5, s6, s7 = a[v, 4], a[v, 5], a[v, 6], a[v, 7]
                        prev = v
                    pi = prow + cols[gc]
                    s0 += flat[o0 + pi]
                    s1 += flat[o1 + pi]
                    s2 += flat[o2 + pi]
                    s3 += flat[o3 + pi]
                    s4 += flat[o4 + pi]
                    s5 += flat[o5 + pi]
                    s6 += flat[o6 + pi]
                    s7 += flat[o7 + pi]
            if prev >= 0:
                a[prev, 0], a[prev, 1], a[prev, 2], a[prev, 3] = s0, s1, s2, s3
                a[prev, 4], a[prev, 5], a[prev, 6], a[prev, 7] = s4, s5, s6, s7
        if wk == color_worker:
            prev = -1
            r0 = g0 = b0 = np.float32(0.0)
            for gr in range(gh):
                rbase = gr * stride * w
                grow = gr * gw
                for gc in range(gw):
                    v = voxel[grow + gc]
                    if v < 0:
                        continue
                    if v != prev:
                        if prev >= 0:
                            csum[prev, 0], csum[prev, 1], csum[prev, 2] = r0, g0, b0
                        r0, g0, b0 = csum[v, 0], csum[v, 1], csum[v, 2]
                        prev = v
                    ci = (rbase + gc * stride) * 3
                    r0 += np.float32(color[ci])
                    g0 += np.float32(color[ci + 1])
                    b0 += np.float32(color[ci + 2])
            if prev >= 0:
                csum[prev, 0], csum[prev, 1], csum[prev, 2] = r0, g0, b0
    return acc, csum


def sum_passes(num_classes: int, threads: int, with_color: bool):
    """The class passes of _voxel_sums and their threads: (pass_k0, pass_k1 int64 [P],
    worker_pass int64 [T+1], color_worker). Passes of 8 classes (the last one shorter), dealt
    to the threads longest-first; the colour walk (~3/4 of a pass) goes to the least loaded."""
    k0 = np.arange(0, num_classes, 8, dtype=np.int64)
    k1 = np.minimum(k0 + 8, num_classes)
    workers = max(1, min(int(threads), k0.size + int(with_color)))
    load = [0.0] * workers
    owned: list[list[int]] = [[] for _ in range(workers)]
    for p in range(k0.size):
        t = min(range(workers), key=lambda i: load[i])
        owned[t].append(p)
        load[t] += (k1[p] - k0[p]) / 8.0
    color_worker = min(range(workers), key=lambda i: load[i]) if with_color else -1
    order = [p for t in range(workers) for p in owned[t]]
    worker_pass = np.zeros(workers + 1, np.int64)
    worker_pass[1:] = np.cumsum([len(o) for o in owned])
    return k0[order], k1[order], worker_pass, color_worker


# ---------------------------------------------------------------------------------- 4. measure
@njit(cache=True, inline="always")
def _measurement_probability(total, n, mix, confidence, offset, floor):
    """max(confidence * total / n + offset, floor) in float32, as
    measurement_log_likelihood_cm computes it before its log (np.maximum keeps NaN)."""
    p = total / n
    if mix:
        p = p * confidence
        p = p + offset
    if not (p >= floor) and p == p:
        p = floor
    return p


@njit(cache=True, parallel=True)
def _voxel_measurements(rank, count, acc, pass_k0, pass_k1, csum, with_color, mix, confidence, offset, floor):
    """One fused measurement per voxel from the sums of _voxel_sums, written to row rank[v]
    (the voxel's place in sorted-key order, int64 [V]): (log measurement float32 [V,C], mean
    colour uint8 [V,3] (128 without colour), number of voxels with a non-finite measurement).
    The logs (~3/4 of the time) run as one flat loop over all V*C values, between a pass that
    forms the probabilities and one that scatters the rows."""
    nv = rank.size
    c = pass_k1.max()
    prob = np.empty((nv, c), np.float32)
    for v in prange(nv):
        n = np.float32(count[v])
        for p in range(pass_k0.size):
            k0 = pass_k0[p]
            for lane in range(pass_k1[p] - k0):
                prob[v, k0 + lane] = _measurement_probability(acc[p, v, lane], n, mix, confidence, offset, floor)
    flat = prob.reshape(nv * c)
    for i in prange(nv * c):
        flat[i] = np.log(flat[i])
    meas = np.empty((nv, c), np.float32)
    colors = np.empty((nv, 3), np.uint8)
    bad = 0
    for v in prange(nv):
        j = rank[v]
        finite = True
        for k in range(c):
            m = prob[v, k]
            meas[j, k] = m
            if not np.isfinite(m):
                finite = False
        if not finite:
            bad += 1
        if with_color:
            n = np.float32(count[v])
            for ch in range(3):
                colors[j, ch] = np.uint8(min(max(np.rint(csum[v, ch] / n), np.float32(0.0)), np.float32(255.0)))
        else:
            colors[j, 0] = colors[j, 1] = colors[j, 2] = 128
    return meas, colors, bad


# ---------------------------------------------------------------------------------- 5. apply
@njit(cache=True)
def _find_range(ukeys, lo_j, hi_j, slab_x, slab_start, yz, index, pos):
    """index[j] (or -1) and insert position pos[j] in the store (VoxelStore.find) of the
    sorted keys ukeys[lo_j:hi_j]. Sorted keys walk the store forwards: the x slab is looked up
    only when x changes, and each yz search starts after the previous key's position (often
    the very next voxel)."""
    cur_x = np.int64(-1) << 40            # no x slab is this far out
    a = b = lo = np.int64(0)
    for j in range(lo_j, hi_j):
        key = ukeys[j]
        x = (key >> 32) - X_OFFSET
        q = np.uint32(key & 0xFFFFFFFF)
        if x != cur_x:
            cur_x = x
            si = np.searchsorted(slab_x, np.int32(x))
            if si < slab_x.size and slab_x[si] == x:
                a, b = slab_start[si], slab_start[si + 1]
            else:                           # no such slab (or an empty store): insert at its place
                a = b = slab_start[si]
            lo = a
        if lo < b and yz[lo] == q:
            p = lo
        else:
            p = lo + np.searchsorted(yz[lo:b], q)
        if p < b and yz[p] == q:
            index[j] = p
            lo = p + 1
        else:
            index[j] = -1
            lo = p
        pos[j] = p


@njit(cache=True, inline="always")
def _update_color_count(i, mean_color, j, color, count):
    n_old = np.int32(count[i])
    w_old = np.float32(min(n_old, 255))
    for k in range(3):
        val = (np.float32(color[i, k]) * w_old + np.float32(mean_color[j, k])) / (w_old + np.float32(1.0))
        color[i, k] = np.uint8(np.rint(val))
    count[i] = np.uint8(min(n_old + 1, COUNT_MAX))


@njit(cache=True, inline="always")
def _encode_uint8_row(lrow, out, inv_range, enc_lut):
    """LogCodec.encode_cm for one voxel: max - l, / log_range, clip 1, sqrt, table."""
    m = lrow[0]
    for k in range(1, lrow.size):
        if lrow[k] > m:
            m = lrow[k]
    for k in range(lrow.size):
        rel = (m - lrow[k]) * inv_range
        rel = min(rel, np.float32(1.0))
        rel = np.sqrt(rel)
        rel = rel * np.float32(16383.0)
        rel = rel + np.float32(0.5)
        out[k] = enc_lut[np.int32(rel)]


@njit(cache=True, parallel=True)
def _find_sorted(ukeys, slab_x, slab_start, yz, chunks):
    """(index int64 [V] (-1 = not stored), insert position int64 [V]) of sorted keys in the
    store: `chunks` contiguous key ranges searched in parallel (_find_range)."""
    nv = ukeys.size
    index = np.empty(nv, np.int64)
    pos = np.empty(nv, np.int64)
    step = (nv + chunks - 1) // chunks
    for t in prange(chunks):
        _find_range(ukeys, t * step, min(nv, (t + 1) * step), slab_x, slab_start, yz, index, pos)
    return index, pos


@njit(cache=True, parallel=True)
def _apply_uint8(index, meas, mean_color, logp, color, count, dec_lut, enc_lut, inv_range):
    """Update the existing voxels (index >= 0, from _find_sorted) in place (decode, add, encode;
    colour, count); encode the new ones into rows: uint8 [V,C] (valid where index < 0)."""
    nv, c = meas.shape
    rows = np.empty((nv, c), np.uint8)
    for j in prange(nv):
        i = index[j]
        lrow = meas[j]                      # scratch: meas[j] is not needed afterwards
        if i >= 0:
            for k in range(c):
                lrow[k] = dec_lut[logp[i, k]] + lrow[k]
            _encode_uint8_row(lrow, logp[i], inv_range, enc_lut)
            _update_color_count(i, mean_color, j, color, count)
        else:
            _encode_uint8_row(lrow, rows[j], inv_range, enc_lut)
    return rows


@njit(cache=True, inline="always")
def _normalise_row(lrow, out):
    """LogCodec float32 encode (_log_normalise_cm) for one voxel: l - max - log(sum exp)."""
    m = lrow[0]
    for k in range(1, lrow.size):
        if lrow[k] > m:
            m = lrow[k]
    total = np.float32(0.0)
    for k in range(lrow.size):
        lrow[k] = lrow[k] - m
        total += np.exp(lrow[k])
    lz = np.log(total)
    for k in range(lrow.size):
        out[k] = lrow[k] - lz


@njit(cache=True, parallel=True)
def _apply_float32(index, meas, mean_color, logp, color, count):
    """_apply_uint8 for the float32 (normalised log-probability) store."""
    nv, c = meas.shape
    rows = np.empty((nv, c), np.float32)
    for j in prange(nv):
        i = index[j]
        lrow = meas[j]                      # scratch (overwritten)
        if i >= 0:
            for k in range(c):
                lrow[k] = logp[i, k] + lrow[k]
            _normalise_row(lrow, logp[i])
            _update_color_count(i, mean_color, j, color, count)
        else:
            _normalise_row(lrow, rows[j])
    return rows


# ---------------------------------------------------------------------------------- drivers
@lru_cache(maxsize=16)
def nearest_maps(h: int, w: int, ph: int, pw: int) -> tuple[np.ndarray, np.ndarray]:
    """Nearest probs row of each depth row int64 [h], column of each depth column [w]
    (centre-aligned; the reference's row_map / col_map)."""
    row_map = np.minimum(((np.arange(h) + 0.5) * (ph / h)).astype(np.int64), ph - 1)
    col_map = np.minimum(((np.arange(w) + 0.5) * (pw / w)).astype(np.int64), pw - 1)
    return row_map, col_map


def pose_coefficients(pose: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """float32 [12]: rows of [R | t] / voxel size, rounded to float32 exactly as
    voxel_map._world_voxel_keys rounds them."""
    inv = np.float32(1.0 / voxel_size_m)
    coef = np.empty(12, np.float32)
    for i in range(3):
        r = pose[i, :3] * inv
        coef[4 * i:4 * i + 3] = r.astype(np.float32)
        coef[4 * i + 3] = np.float32(pose[i, 3] * inv)
    return coef


def frame_measurements(depth_m, planes, ph, pw, x_n, y_n, pose, voxel_size_m, *, color_flat,
                       min_depth, max_depth, stride, confidence, floor, threads):
    """Valid pixels -> one measurement per voxel. Returns (points, sorted unique keys int64
    [V], log measurement float32 [V,C], mean colour uint8 [V,3], non-finite voxel count)."""
    h, w = depth_m.shape
    gh, gw = -(-h // stride), -(-w // stride)
    keys = np.empty(gh * gw, np.int64)
    dt = depth_m.dtype.type
    c = planes.shape[0]
    row_map, col_map = nearest_maps(h, w, ph, pw)
    with _LOCK:
        numba.set_num_threads(threads)
        bad = _pixel_keys(depth_m, x_n, y_n, stride, dt(min_depth), dt(max_depth),
                          pose_coefficients(pose, voxel_size_m), keys)
        limits = {0: (-X_OFFSET, X_OFFSET - 1), 1: (COORD_MIN, COORD_MAX), 2: (COORD_MIN, COORD_MAX)}
        for i in range(3):
            if bad[i]:
                raise OutOfRangeError(f"voxel {'xyz'[i]} coordinates must lie in [{limits[i][0]}, {limits[i][1]}] "
                                      f"voxels from the origin; a point is too far away")
        capacity = 1 << max(10, (gh * gw // (4 * threads)).bit_length())   # per partition
        voxel, ukeys_seen, count, _ = _assign_voxels(keys, gw, capacity, threads)
        points = int(count.sum())
        if points == 0:
            return 0, ukeys_seen, np.zeros((0, c), np.float32), np.zeros((0, 3), np.uint8), 0
        with_color = color_flat.size > 0
        pass_k0, pass_k1, worker_pass, color_worker = sum_passes(c, threads, with_color)
        acc, csum = _voxel_sums(voxel, ukeys_seen.size, gh, gw, stride, row_map, col_map, pw, planes, color_flat, w,
                                pass_k0, pass_k1, worker_pass, color_worker)
        order = np.argsort(ukeys_seen)
        rank = np.empty_like(order)
        rank[order] = np.arange(order.size)
        meas, mean_color, nonfinite = _voxel_measurements(
            rank, count, acc, pass_k0, pass_k1, csum, with_color, confidence != 1.0, np.float32(confidence),
            np.float32((1.0 - confidence) / c), np.float32(floor))
    return points, ukeys_seen[order], meas, mean_color, int(nonfinite)


def apply_measurements(store, codec, ukeys, meas, mean_color, threads):
    """meas is overwritten (scratch). Update the store's existing voxels in place; returns (index [V] (-1 = new), insert
    positions [V], encoded rows of the new voxels [V,C] (store dtype; valid where index < 0))."""
    chunks = max(1, min(int(threads), ukeys.size // 256))   # key ranges searched in parallel
    with _LOCK:
        numba.set_num_threads(threads)
        index, pos = _find_sorted(ukeys, store.slab_x, store.slab_start, store.yz, chunks)
        if codec.kind == "uint8":
            rows = _apply_uint8(index, meas, mean_color, store.logp, store.color, store.count,
                                _decode_lut(codec.log_range), _ENC_LUT, np.float32(1.0 / codec.log_range))
        else:
            rows = _apply_float32(index, meas, mean_color, store.logp, store.color, store.count)
    return index, pos, rows
