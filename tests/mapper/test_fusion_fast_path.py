"""The class-major integrate path (per-class segment sums, packed sort, class-major codec) gives
the same fused log-probabilities as a straightforward reference (np.unique + np.add.at in
float64) and exactly the same uint8 store as the row-major path it replaced."""
import numpy as np
import pytest

from matmap.mapper.fusion import (LogCodec, _sorted_segments, _stable_argsort, aggregate_frame,
                           aggregate_frame_planes, measurement_log_likelihood)
from matmap.mapper.geometry import Intrinsics, valid_pixels
from matmap.mapper.voxel_map import SemanticVoxelMap, camera_columns, world_voxel_keys
from matmap.mapper.keys import keys_to_coords, sort_keys
from mapper_test_frames import C, random_frame

NAMES = [f"c{i}" for i in range(C)]
K = Intrinsics(64, 48, 60.0, 62.0, 31.5, 23.5, skew=0.7)


def reference_fusion(frames, voxel_size_m, floor, confidence, stride):
    """(sorted keys, normalised log-probs float64 [V,C], frames that saw each voxel [V]).

    Per voxel: sum over frames of log(max(c * mean + (1 - c) / C, floor)), normalised; the mean
    over the frame's pixels in the voxel, computed with np.unique + np.add.at in float64."""
    total: dict[int, np.ndarray] = {}
    seen: dict[int, int] = {}
    for depth, probs, _, pose in frames:
        flat = valid_pixels(depth, min_depth=0.1, max_depth=4.0, stride=stride)
        keys = world_voxel_keys(camera_columns(flat, depth, K), pose, voxel_size_m)
        ph, pw = probs.shape[1:]
        rows, cols = np.divmod(flat, K.width)
        r = np.minimum(((rows + 0.5) * (ph / K.height)).astype(np.int64), ph - 1)
        c = np.minimum(((cols + 0.5) * (pw / K.width)).astype(np.int64), pw - 1)
        p = probs.reshape(C, -1)[:, r * pw + c].T.astype(np.float64)
        ukeys, inv = np.unique(keys, return_inverse=True)
        sums = np.zeros((ukeys.size, C))
        np.add.at(sums, inv, p)
        mean = sums / np.bincount(inv)[:, None]
        meas = np.log(np.maximum(confidence * mean + (1 - confidence) / C, floor))
        for key, m in zip(ukeys.tolist(), meas):
            total[key] = total.get(key, 0.0) + m
            seen[key] = seen.get(key, 0) + 1
    keys = np.array(sorted(total), np.int64)
    logp = np.stack([total[k] for k in keys.tolist()])
    logp -= logp.max(axis=1, keepdims=True)
    logp -= np.log(np.exp(logp).sum(axis=1, keepdims=True))
    return keys, logp, np.array([seen[k] for k in keys.tolist()])


@pytest.mark.parametrize("stride,probs_hw,confidence", [(1, (48, 64), 1.0), (2, (48, 64), 0.8),
                                                        (1, (30, 40), 0.9)])
def test_fused_log_probabilities_match_a_straightforward_reference(stride, probs_hw, confidence):
    rng = np.random.default_rng(stride * 10 + probs_hw[0])
    frames = [random_frame(rng, probs_hw) for _ in range(4)]
    m = SemanticVoxelMap(NAMES, 0.05, probability_floor=1e-3, measurement_confidence=confidence,
                         log_storage="float32")
    for depth, probs, color, pose in frames:
        m.integrate_frame(depth, probs, K, pose, color=color, stride=stride)
    keys, ref, seen = reference_fusion(frames, 0.05, 1e-3, confidence, stride)
    assert len(m) == keys.size > 50
    assert np.array_equal(m.store.coords(), keys_to_coords(keys))
    assert np.array_equal(sort_keys(m.store.coords()), keys)
    np.testing.assert_allclose(m.store.logp, ref, atol=2e-5)
    assert np.array_equal(m.store.count, seen) and seen.max() > 1  # one measurement per voxel per frame


def row_major_map(frames, storage, stride):
    """The previous implementation of integrate_frame: probs moved to [h*w, C] rows, one CSR x
    dense product (aggregate_frame), row-major measurement and LogCodec.encode/decode."""
    codec = LogCodec(storage)
    store: dict[int, np.ndarray] = {}
    for depth, probs, _, pose in frames:
        flat = valid_pixels(depth, min_depth=0.1, max_depth=4.0, stride=stride)
        keys = world_voxel_keys(camera_columns(flat, depth, K), pose, 0.05)
        rows = np.ascontiguousarray(probs.reshape(C, -1).T)
        ukeys, _, mean, _ = aggregate_frame(keys, rows, flat)
        meas = measurement_log_likelihood(mean, confidence=1.0, floor=1e-3)
        old = np.array([store[k] for k in ukeys.tolist() if k in store])
        hit = np.array([k in store for k in ukeys.tolist()])
        out = np.empty((ukeys.size, C), codec.dtype)
        if hit.any():
            out[hit] = codec.encode(codec.decode(old) + meas[hit])
        out[~hit] = codec.encode(meas[~hit])
        store.update(zip(ukeys.tolist(), out))
    keys = np.array(sorted(store), np.int64)
    return keys, np.stack([store[k] for k in keys.tolist()])


@pytest.mark.parametrize("storage", ["uint8", "float32"])
@pytest.mark.parametrize("stride", [1, 2])
def test_class_major_path_equals_the_row_major_path(storage, stride):
    rng = np.random.default_rng(7 + stride)
    frames = [random_frame(rng) for _ in range(3)]
    m = SemanticVoxelMap(NAMES, 0.05, log_storage=storage)
    for depth, probs, color, pose in frames:
        m.integrate_frame(depth, probs, K, pose, color=color, stride=stride)
    keys, logp = row_major_map(frames, storage, stride)
    assert np.array_equal(sort_keys(m.store.coords()), keys)
    if storage == "uint8":
        assert np.array_equal(m.store.logp, logp)  # same float32 operations, same quantised bytes
    else:
        np.testing.assert_allclose(m.store.logp, logp, atol=1e-5)  # np.log/np.exp SIMD tails: ulps


def test_aggregate_frame_planes_equals_aggregate_frame():
    rng = np.random.default_rng(3)
    n, p = 5000, 900
    keys = np.repeat(rng.integers(0, 300, n // 4), 4)[:n] << np.int64(20)  # runs of equal keys
    keys[rng.random(n) < 0.2] += 1
    planes = rng.random((C, p), dtype=np.float32)
    index = rng.integers(0, p, n)
    colors = rng.integers(0, 256, (p, 3)).astype(np.float32)
    uk, first, mean_rows, col_rows = aggregate_frame(keys, np.ascontiguousarray(planes.T), index, colors, index)
    uk2, mean_cm, col_cm = aggregate_frame_planes(keys, planes, index, colors, index)
    assert np.array_equal(uk, uk2) and np.array_equal(uk, np.unique(keys))
    assert np.array_equal(keys[first], uk)
    np.testing.assert_array_equal(mean_cm, mean_rows.T)
    np.testing.assert_array_equal(col_cm, col_rows)


@pytest.mark.parametrize("span_bits", [8, 40, 62])
def test_stable_argsort_and_segments(span_bits):
    rng = np.random.default_rng(span_bits)
    keys = rng.integers(0, 2 ** span_bits, 3000, dtype=np.int64)
    keys = np.repeat(keys, rng.integers(1, 4, keys.size))  # runs, and many duplicates when 8 bits
    keys[::7] = keys[0]
    assert np.array_equal(_stable_argsort(keys), np.argsort(keys, kind="stable"))
    order, ukeys, seg = _sorted_segments(keys)
    assert np.array_equal(order, np.argsort(keys, kind="stable"))
    u, counts = np.unique(keys, return_counts=True)
    assert np.array_equal(ukeys, u)
    assert np.array_equal(np.diff(seg), counts) and seg[0] == 0 and seg[-1] == keys.size
    # no runs at all (every key differs from its neighbour)
    distinct = rng.permutation(1000).astype(np.int64)
    order, ukeys, seg = _sorted_segments(distinct)
    assert np.array_equal(order, np.argsort(distinct)) and np.array_equal(seg, np.arange(1001))


def test_class_major_codec_is_the_transpose_of_the_row_major_codec():
    rng = np.random.default_rng(1)
    logp = (rng.standard_normal((500, C)) * 15).astype(np.float32)
    for kind in ("uint8", "float32"):
        codec = LogCodec(kind)
        stored = codec.encode(logp)
        assert stored.shape == (500, C) and stored.flags.c_contiguous
        assert np.array_equal(codec.encode_cm(np.ascontiguousarray(logp.T)), stored.T)
        assert np.array_equal(codec.decode_cm(stored), codec.decode(stored).T)
