"""The compiled integrate path (mapper.kernels, backend='numba', the default) builds the same
map as the numpy reference path (backend='numpy') from the same frames: same voxels, counts,
colours and frame stats; uint8 codes equal or one step apart on a tiny fraction, float32
log-probabilities within 1e-5 (float32 log/exp: libm there, numpy's SIMD routines here)."""
import numpy as np
import pytest

from matmap.mapper import kernels, store_merge, threads
from matmap.mapper.fusion import softmax_rows
from matmap.mapper.geometry import Intrinsics
from matmap.mapper.voxel_map import SemanticVoxelMap, warm_up_kernels
from mapper_test_frames import C, random_frame

NAMES = [f"c{i}" for i in range(C)]
K = Intrinsics(64, 48, 60.0, 62.0, 31.5, 23.5, skew=0.7)


def build_pair(frames, *, stride=1, with_color=(True,), **kw):
    """(numpy map, compiled map, per-frame stats pairs) from the same frames."""
    maps = {b: SemanticVoxelMap(NAMES, 0.05, backend=b, **kw) for b in ("numpy", "numba")}
    stats = []
    for i, (depth, probs, color, pose) in enumerate(frames):
        col = color if with_color[i % len(with_color)] else None
        stats.append(tuple(m.integrate_frame(depth, probs, K, pose, color=col, stride=stride)
                           for m in maps.values()))
    return maps["numpy"], maps["numba"], stats


def assert_same_map(ref: SemanticVoxelMap, fast: SemanticVoxelMap) -> None:
    a, b = ref.store, fast.store
    assert len(a) == len(b) > 0
    for name in ("slab_x", "slab_start", "yz", "count", "color", "block_keys", "block_count"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.logp.dtype == b.logp.dtype and a.logp.shape == b.logp.shape
    if a.logp.dtype == np.uint8:
        step = np.abs(a.logp.astype(np.int16) - b.logp.astype(np.int16))
        assert step.max() <= 1 and np.mean(step > 0) <= 1e-3
    else:
        np.testing.assert_allclose(a.logp, b.logp, atol=1e-5, rtol=0)
    pa, pb = softmax_rows(ref.codec.decode(a.logp)), softmax_rows(fast.codec.decode(b.logp))
    np.testing.assert_allclose(pa, pb, atol=1e-5, rtol=0)
    assert ref.frames == fast.frames


@pytest.mark.parametrize("storage", ["uint8", "float32"])
@pytest.mark.parametrize("stride", [1, 2])
@pytest.mark.parametrize("probs_hw", [(48, 64), (30, 40)])   # (30, 40): probs smaller than depth
def test_compiled_path_builds_the_reference_map(storage, stride, probs_hw):
    rng = np.random.default_rng(100 * stride + probs_hw[0])
    frames = [random_frame(rng, probs_hw) for _ in range(5)]
    ref, fast, stats = build_pair(frames, stride=stride, with_color=(True, False, True),
                                  log_storage=storage, measurement_confidence=0.9)
    for s_ref, s_fast in stats:
        assert s_ref == s_fast
    assert sum(s.voxels_updated - s.voxels_created for s, _ in stats) > 100   # existing voxels updated
    assert sum(s.voxels_created for s, _ in stats[1:]) > 50                  # new ones inserted later
    assert_same_map(ref, fast)


def test_uint8_codes_are_mostly_identical():
    """The same float32 operations in the same order, except log: nearly every byte equal."""
    rng = np.random.default_rng(5)
    ref, fast, _ = build_pair([random_frame(rng) for _ in range(4)])
    assert np.mean(ref.store.logp == fast.store.logp) >= 0.999


def test_float64_depth_and_full_confidence():
    rng = np.random.default_rng(11)
    frames = [random_frame(rng, depth_dtype=np.float64) for _ in range(3)]
    ref, fast, stats = build_pair(frames, measurement_confidence=1.0)
    assert all(a == b for a, b in stats)
    assert_same_map(ref, fast)


@pytest.mark.parametrize("kw", [dict(max_voxels=1500, eviction="refuse"),
                                dict(max_voxels=1500, eviction="farthest"),
                                dict(clearing_radius_m=1.6)])
def test_memory_bounds_agree(kw):
    rng = np.random.default_rng(21)
    ref, fast, stats = build_pair([random_frame(rng) for _ in range(4)], **kw)
    assert all(a == b for a, b in stats)
    assert any(a.voxels_refused or a.voxels_evicted for a, _ in stats)
    assert_same_map(ref, fast)


def test_threads_do_not_change_the_map():
    rng = np.random.default_rng(31)
    frames = [random_frame(rng) for _ in range(3)]
    maps = [SemanticVoxelMap(NAMES, 0.05, threads=t) for t in (1, 2)]
    for depth, probs, color, pose in frames:
        for m in maps:
            m.integrate_frame(depth, probs, K, pose, color=color)
    for name in ("yz", "logp", "count", "color"):
        assert np.array_equal(getattr(maps[0].store, name), getattr(maps[1].store, name))


def test_nan_probs_raise_before_any_change():
    rng = np.random.default_rng(41)
    depth, probs, color, pose = random_frame(rng)
    m = SemanticVoxelMap(NAMES, 0.05)
    m.integrate_frame(depth, probs, K, pose, color=color)
    before = (m.store.logp.copy(), m.store.count.copy(), m.frames)
    bad = probs.copy()
    bad[:, 10:20, 10:20] = np.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        m.integrate_frame(depth, bad, K, pose, color=color)
    assert np.array_equal(m.store.logp, before[0]) and np.array_equal(m.store.count, before[1])
    assert m.frames == before[2]


def test_point_outside_the_key_range_raises_like_the_reference():
    """A pose whose view leaves the map's extent is refused up front (the same typed
    OutOfRangeError on both backends, nothing changed); the per-point range checks of the two
    key paths, the last line behind it, still agree with each other."""
    from matmap.mapper.errors import OutOfRangeError
    from matmap.mapper.geometry import ray_table
    from matmap.mapper.voxel_map import _world_voxel_keys
    rng = np.random.default_rng(51)
    depth, probs, color, pose = random_frame(rng)
    pose[1, 3] = 700.0   # 700 m: beyond +-655 m of y at 2 cm
    messages = []
    for backend in ("numpy", "numba"):
        m = SemanticVoxelMap(NAMES, 0.02, backend=backend)
        with pytest.raises(OutOfRangeError, match="translation y") as exc:
            m.integrate_frame(depth, probs, K, pose)
        messages.append(str(exc.value))
        assert len(m) == 0 and m.frames == 0
    assert messages[0] == messages[1]
    x_n, y_n = ray_table(K)
    flat = np.flatnonzero((depth >= 0.1) & (depth <= 4.0))
    cols = [x_n[flat] * depth.ravel()[flat], y_n[flat] * depth.ravel()[flat], depth.ravel()[flat].astype(np.float32)]
    with pytest.raises(OutOfRangeError, match="voxel y coordinates") as ref:
        _world_voxel_keys(cols, pose, 0.02)
    planes = np.ascontiguousarray(probs).reshape(C, -1)
    with pytest.raises(OutOfRangeError, match="voxel y coordinates") as fast:
        kernels.frame_measurements(depth, planes, 48, 64, x_n, y_n, pose, 0.02, color_flat=np.zeros(0, np.uint8),
                                   min_depth=0.1, max_depth=4.0, stride=1, confidence=1.0, floor=1e-3, threads=1)
    assert str(ref.value) == str(fast.value)


def test_empty_frame_and_argument_checks():
    m = SemanticVoxelMap(NAMES, 0.05)
    probs = np.full((C, 48, 64), 1.0 / C, np.float32)
    s = m.integrate_frame(np.zeros((48, 64), np.float32), probs, K, np.eye(4))
    assert (s.points, s.voxels_updated, m.frames, len(m)) == (0, 0, 1, 0)
    with pytest.raises(ValueError, match="stride"):
        m.integrate_frame(np.ones((48, 64), np.float32), probs, K, np.eye(4), stride=0)
    with pytest.raises(ValueError, match="min_depth"):
        m.integrate_frame(np.ones((48, 64), np.float32), probs, K, np.eye(4), min_depth=3.0, max_depth=2.0)
    with pytest.raises(ValueError, match="backend"):
        SemanticVoxelMap(NAMES, 0.05, backend="cuda")
    with pytest.raises(ValueError, match="threads"):
        SemanticVoxelMap(NAMES, 0.05, threads=0)


def test_mapper_threads_from_argument_environment_and_affinity(monkeypatch):
    import numba
    import os
    monkeypatch.delenv(threads.THREADS_ENV, raising=False)
    cpus = len(os.sched_getaffinity(0))
    quota = threads.cpu_quota() or cpus
    assert threads.mapper_threads() == min(cpus, quota, numba.config.NUMBA_NUM_THREADS)
    assert threads.mapper_threads(1) == 1
    monkeypatch.setenv(threads.THREADS_ENV, "1")
    assert threads.mapper_threads() == 1
    monkeypatch.setenv(threads.THREADS_ENV, "many")
    with pytest.raises(ValueError, match=threads.THREADS_ENV):
        threads.mapper_threads()
    with pytest.raises(ValueError, match="positive"):
        threads.mapper_threads(0)


def test_warm_up_compiles_every_kernel():
    seconds = warm_up_kernels()
    assert seconds >= 0
    for fn in (store_merge._merge_rows, kernels._pixel_keys, kernels._assign_voxels, kernels._voxel_sums,
               kernels._voxel_measurements, kernels._find_sorted, kernels._apply_uint8, kernels._apply_float32):
        assert fn.signatures, fn.__name__


def test_cpu_quota_reads_cgroup_v2_and_v1(tmp_path):
    v2 = tmp_path / "v2"
    v2.mkdir()
    (v2 / "cpu.max").write_text("150000 100000\n")
    assert threads.read_cpu_quota(str(v2)) == 2
    (v2 / "cpu.max").write_text("max 100000\n")
    assert threads.read_cpu_quota(str(v2)) is None
    v1 = tmp_path / "v1"
    (v1 / "cpu").mkdir(parents=True)
    (v1 / "cpu" / "cpu.cfs_quota_us").write_text("100000\n")
    (v1 / "cpu" / "cpu.cfs_period_us").write_text("100000\n")
    assert threads.read_cpu_quota(str(v1)) == 1
    (v1 / "cpu" / "cpu.cfs_quota_us").write_text("-1\n")
    assert threads.read_cpu_quota(str(v1)) is None
    assert threads.read_cpu_quota(str(tmp_path / "absent")) is None


@pytest.mark.parametrize("dtype,row", [(np.uint32, ()), (np.uint8, (23,)), (np.float32, (23,)),
                                       (np.int64, ()), (np.uint16, ())])
def test_insert_rows_equals_np_insert(dtype, row):
    rng = np.random.default_rng(61)
    for m, n in ((0, 5), (50, 0), (50, 7), (1, 30)):
        old = rng.integers(0, 200, (m,) + row).astype(dtype)
        new = rng.integers(0, 200, (n,) + row).astype(dtype)
        pos = np.sort(rng.integers(0, m + 1, n))
        out = store_merge.insert_rows(old, pos, new)
        assert out.dtype == old.dtype and out.flags.c_contiguous
        assert np.array_equal(out, np.insert(old, pos, new, axis=0))


@pytest.mark.parametrize("parts", [1, 2, 3])
def test_hash_partitions_find_every_voxel_once(parts):
    """_assign_voxels with 1-3 hash partitions: the unique keys, their pixel counts and the
    voxel id of every pixel agree with np.unique (runs and repeats above included)."""
    rng = np.random.default_rng(71)
    gw = 40
    keys = np.repeat(rng.integers(0, 300, 2000).astype(np.int64) * 1000003, 2)  # runs of 2
    keys = np.concatenate([keys, keys[:gw]])                                        # a repeated row
    keys[rng.random(keys.size) < 0.1] = -1
    slot, ukeys, count, off = kernels._assign_voxels(keys, gw, 64, parts)   # 64: forces rehashes
    assert off[0] == 0 and off[-1] == ukeys.size and np.all(np.diff(off) >= 0)
    valid = keys >= 0
    ref_keys, ref_counts = np.unique(keys[valid], return_counts=True)
    order = np.argsort(ukeys)
    assert np.array_equal(ukeys[order], ref_keys) and np.array_equal(count[order], ref_counts)
    assert slot.dtype == np.int32 and np.array_equal(ukeys[slot[valid]], keys[valid]) and np.all(slot[~valid] == -1)
    first = [int(np.flatnonzero(keys == k)[0]) for k in ukeys]     # each partition in first-seen order
    for t in range(parts):
        assert first[off[t]:off[t + 1]] == sorted(first[off[t]:off[t + 1]])


def test_thread_chooser_uses_the_faster_count_and_keeps_probing():
    chooser = threads.ThreadChooser(probe_every=4, alpha=0.5)
    key = ((480, 640), (480, 640), 1, True)
    times = {1: 0.020, 2: 0.050}             # a busy second core: 1 thread is faster
    picks = []
    for _ in range(12):
        t = chooser.pick(key, 2)
        picks.append(t)
        chooser.record(key, t, times[t])
    # each measured once first, then the faster one, and every 4th frame the other
    assert picks == [2, 1, 1, 2, 1, 1, 1, 2, 1, 1, 1, 2]
    times = {1: 0.023, 2: 0.015}             # the core is free again: 3 probes to switch back
    for _ in range(12):
        t = chooser.pick(key, 2)
        chooser.record(key, t, times[t])
    assert chooser.pick(key, 2) == 2
    assert chooser.pick(key, 1) == 1         # one CPU: nothing to choose
    assert chooser.pick(((1, 1), (1, 1), 1, False), 2) == 2   # another geometry starts afresh


@pytest.mark.parametrize("chunks", [1, 3])
def test_sorted_key_search_agrees_with_the_store(chunks):
    """_find_sorted (chunks of _find_range: slab cached, yz search from the previous key)
    gives VoxelStore.find's index and insert position for present keys, absent keys in
    present slabs, and keys in absent slabs before, between and after the stored ones."""
    from matmap.mapper.keys import sort_keys
    rng = np.random.default_rng(5)
    m = SemanticVoxelMap(("a", "b"), 0.1, backend="numpy")
    pts = rng.integers(-40, 40, (3000, 3)).astype(np.float32) * 0.1 + 0.05
    pts = pts[(pts[:, 0] < -1.0) | (pts[:, 0] > 1.0)]          # a gap of absent x slabs
    m.integrate_points(pts, np.full((pts.shape[0], 2), 0.5, np.float32))
    stored = m.store.coords()
    queries = np.concatenate([stored[rng.random(len(stored)) < 0.5],
                              rng.integers(-60, 60, (2000, 3))]).astype(np.int64)
    keys = np.unique(sort_keys(queries))
    order_xyz = queries[np.unique(sort_keys(queries), return_index=True)[1]]
    ref_index, ref_pos = m.store.find(order_xyz)
    index, pos = kernels._find_sorted(keys, m.store.slab_x, m.store.slab_start, m.store.yz, chunks)
    assert (ref_index >= 0).sum() > 500 and (ref_index < 0).sum() > 500
    assert np.array_equal(index, ref_index) and np.array_equal(pos, ref_pos)
