"""SemanticVoxelMap: frame integration geometry, bounded memory, stats, input validation."""
import numpy as np
import pytest

from matmap.mapper.classes import MINC_CLASSES
from matmap.mapper.geometry import Intrinsics
from matmap.mapper.voxel_map import SemanticVoxelMap
from matmap.mapper.keys import sort_keys
from matmap.mapper.voxel_store import VoxelStore

NAMES = ["a", "b", "c"]


def uniform(n, c=3):
    return np.full((n, c), 1.0 / c, np.float32)


def test_integrate_frame_places_voxels_where_the_surface_is():
    # a wall 2 m in front of a camera at (1, 0, 0) looking along world +x
    k = Intrinsics(40, 30, 30.0, 30.0, 19.5, 14.5)
    depth = np.full((30, 40), 2.0, np.float32)
    pose = np.eye(4)
    pose[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # camera z -> world x, camera x -> world -y
    pose[:3, 3] = [1.0, 0.0, 0.0]
    probs = np.zeros((3, 30, 40), np.float32)
    probs[1] = 1.0
    m = SemanticVoxelMap(NAMES, 0.1)
    st = m.integrate_frame(depth, probs, k, pose, color=np.full((30, 40, 3), 200, np.uint8))
    assert st.points == 1200 and st.voxels_updated == len(m) > 0
    v = m.voxel_arrays()
    np.testing.assert_allclose(v.centers[:, 0], 3.05, atol=1e-5)   # x = 1 + 2 m, voxel centre
    assert np.all(np.abs(v.centers[:, 1]) <= 1.35 + 0.05) and np.all(v.labels == 1)
    assert np.all(v.colors == 200)


def test_store_lookup_insert_delete_consistent():
    rng = np.random.default_rng(0)
    st = VoxelStore(3)
    seen = set()
    for _ in range(5):
        xyz = np.unique(rng.integers(-50, 50, size=(500, 3)).astype(np.int32), axis=0)
        xyz = xyz[np.argsort(sort_keys(xyz), kind="stable")]
        idx, pos = st.find(xyz)
        assert all((tuple(p) in seen) == (i >= 0) for p, i in zip(xyz.tolist(), idx))
        new = idx < 0
        st.insert(xyz[new], pos[new], np.zeros((new.sum(), 3), np.uint8), np.zeros((new.sum(), 3), np.uint8),
                  np.ones(new.sum(), np.uint8))
        seen |= {tuple(p) for p in xyz.tolist()}
        assert len(st) == len(seen)
    coords = st.coords()
    assert {tuple(p) for p in coords.tolist()} == seen
    k = sort_keys(coords)
    assert np.all(np.diff(k) > 0)  # kept sorted, no duplicates
    box = st.box_indices(np.array([-10, -5, 0]), np.array([10, 5, 20]))
    expect = {p for p in seen if -10 <= p[0] <= 10 and -5 <= p[1] <= 5 and 0 <= p[2] <= 20}
    assert {tuple(p) for p in st.coords(box).tolist()} == expect
    keep = coords[:, 0] % 2 == 0
    st.keep(keep)
    assert {tuple(p) for p in st.coords().tolist()} == {p for p in seen if p[0] % 2 == 0}


def test_max_voxels_farthest_eviction_and_refusal():
    pts = np.array([[x + 0.5, 0.5, 0.5] for x in range(10)], float)
    m = SemanticVoxelMap(NAMES, 1.0, max_voxels=6, eviction="farthest", eviction_low_water=1.0)
    st = m.integrate_points(pts, uniform(10), camera_position=[0, 0, 0])
    assert len(m) == 6 and st.voxels_evicted == 4
    assert sorted(m.voxel_arrays().centers[:, 0].tolist()) == [0.5, 1.5, 2.5, 3.5, 4.5, 5.5]
    # default low water (0.9): evicts below the cap, so the next frames do not evict again
    m = SemanticVoxelMap(NAMES, 1.0, max_voxels=10)
    m.integrate_points(pts[:9] + [[0, 0, 1]], uniform(9), camera_position=[0, 0, 0])
    st = m.integrate_points(pts, uniform(10), camera_position=[0, 0, 0])
    assert len(m) == 9 and st.voxels_evicted == 10
    assert m.voxel_arrays().centers[:, 0].max() < 4.6
    r = SemanticVoxelMap(NAMES, 1.0, max_voxels=6, eviction="refuse")
    r.integrate_points(pts[:4], uniform(4), camera_position=[0, 0, 0])
    st = r.integrate_points(pts, uniform(10), camera_position=[9, 0, 0])
    assert len(r) == 6 and st.voxels_refused == 4
    # the 4 old voxels stay and were updated, the 2 admitted new ones are nearest the camera
    assert sorted(r.voxel_arrays().centers[:, 0].tolist()) == [0.5, 1.5, 2.5, 3.5, 8.5, 9.5]
    assert sorted(r.voxel_arrays().observations.tolist()) == [1, 1, 2, 2, 2, 2]


def test_clearing_radius_keeps_a_local_map():
    pts = np.array([[x + 0.5, 0.5, 0.5] for x in range(10)], float)
    m = SemanticVoxelMap(NAMES, 1.0, clearing_radius_m=3.0)
    m.integrate_points(pts, uniform(10), camera_position=[0.5, 0.5, 0.5])
    assert sorted(m.voxel_arrays().centers[:, 0].tolist()) == [0.5, 1.5, 2.5, 3.5]


def test_stats_count_every_byte_and_stay_within_budget():
    rng = np.random.default_rng(0)
    m = SemanticVoxelMap(MINC_CLASSES, 0.02)
    # a wavy surface (maps hold surfaces: tens of voxels per occupied 8^3 block)
    xy = rng.uniform(0, 3, size=(60000, 2))
    pts = np.c_[xy, 0.2 * np.sin(3 * xy[:, 0]) + 0.1 * xy[:, 1]]
    m.integrate_points(pts, rng.dirichlet(np.ones(23), len(pts)).astype(np.float32))
    s = m.stats()
    st = m.store
    assert s.voxels == len(m)
    assert s.bytes == sum(a.nbytes for a in (st.slab_x, st.slab_start, st.yz, st.logp, st.color, st.count,
                                             st.block_keys, st.block_count))
    assert s.bytes_per_voxel <= 32.0
    assert s.blocks == np.unique(m.store.coords() >> 3, axis=0).shape[0]
    st.keep(m.store.coords()[:, 0] < 50)  # the incremental block table follows deletions
    assert m.stats().blocks == np.unique(m.store.coords() >> 3, axis=0).shape[0]


def test_bad_inputs_raise_clear_errors():
    k = Intrinsics(4, 3, 10.0, 10.0, 1.5, 1.0)
    m = SemanticVoxelMap(NAMES, 0.1)
    d = np.ones((3, 4), np.float32)
    p = np.ones((3, 3, 4), np.float32) / 3
    with pytest.raises(ValueError, match="probs"):
        m.integrate_frame(d, np.ones((2, 3, 4), np.float32), k, np.eye(4))
    with pytest.raises(ValueError, match="depth_m"):
        m.integrate_frame(np.ones((3, 4), np.uint16), p, k, np.eye(4))
    with pytest.raises(ValueError, match="does not match"):
        m.integrate_frame(np.ones((4, 4), np.float32), p, k, np.eye(4))
    bad_pose = np.eye(4)
    bad_pose[0, 0] = 2.0
    with pytest.raises(ValueError, match="rotation"):
        m.integrate_frame(d, p, k, bad_pose)
    with pytest.raises(ValueError, match="color"):
        m.integrate_frame(d, p, k, np.eye(4), color=np.zeros((3, 4, 3), np.float32))
    with pytest.raises(ValueError, match="NaN"):
        m.integrate_points(np.array([[np.nan, 0, 0]]), uniform(1))
    with pytest.raises(ValueError, match="voxel_size_m"):
        SemanticVoxelMap(NAMES, 0.0)
    with pytest.raises(ValueError, match="probability_floor"):
        SemanticVoxelMap(NAMES, 0.1, probability_floor=0.5)
    with pytest.raises(ValueError, match="probs contains NaN"):
        m.integrate_frame(d, np.full((3, 3, 4), np.nan, np.float32), k, np.eye(4))
    with pytest.raises(ValueError, match="too far"):
        m.integrate_points(np.array([[0.0, 1e4, 0.0]]), uniform(1))
    assert len(m) == 0  # nothing half-applied
    st = m.integrate_frame(np.zeros((3, 4), np.float32), p, k, np.eye(4))
    assert st.points == 0 and len(m) == 0
