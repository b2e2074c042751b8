"""Snapshot round trip, atomic save, rejection of corrupt/foreign/newer files, PLY export."""
import struct

import numpy as np
import pytest

from matmap.mapper.classes import MINC_CLASSES
from matmap.mapper.persistence import MAGIC, SnapshotError
from matmap.mapper.voxel_map import SemanticVoxelMap


@pytest.fixture(params=["uint8", "float32"])
def filled_map(request):
    rng = np.random.default_rng(0)
    m = SemanticVoxelMap(MINC_CLASSES, 0.05, probability_floor=2e-3, measurement_confidence=0.8,
                         max_voxels=50000, log_storage=request.param)
    for _ in range(3):
        pts = rng.uniform(-2, 2, size=(4000, 3))
        probs = rng.dirichlet(np.ones(23) * 0.3, size=4000).astype(np.float32)
        cols = rng.integers(0, 256, size=(4000, 3), dtype=np.uint8)
        m.integrate_points(pts, probs, cols)
    return m


def test_round_trip_is_exact(filled_map, tmp_path):
    path = tmp_path / "maps" / "a.map"
    filled_map.save(path)
    assert [p.name for p in path.parent.iterdir()] == ["a.map"]  # no temp file left behind
    loaded = SemanticVoxelMap.load(path)
    for name in ("slab_x", "slab_start", "yz", "logp", "color", "count", "block_keys", "block_count"):
        a, b = getattr(filled_map.store, name), getattr(loaded.store, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name
    assert loaded.class_names == filled_map.class_names and loaded.codec == filled_map.codec
    assert (loaded.voxel_size_m, loaded.probability_floor, loaded.measurement_confidence, loaded.max_voxels,
            loaded.frames) == (0.05, 2e-3, 0.8, 50000, 3)
    q1 = filled_map.query_sphere([0, 0, 0], 1.0)
    q2 = loaded.query_sphere([0, 0, 0], 1.0)
    assert q1 == q2
    assert SemanticVoxelMap.from_bytes(filled_map.to_bytes()).to_bytes() == filled_map.to_bytes()
    # a loaded map keeps fusing like the original
    pts = np.array([[0.1, 0.1, 0.1]])
    pr = np.full((1, 23), 1 / 23, np.float32)
    filled_map.integrate_points(pts, pr)
    loaded.integrate_points(pts, pr)
    assert filled_map.to_bytes() == loaded.to_bytes()


def test_corrupt_truncated_foreign_and_newer_files_are_rejected(filled_map, tmp_path):
    data = bytearray(filled_map.to_bytes())
    flipped = bytearray(data)
    flipped[len(flipped) // 2] ^= 0xFF
    with pytest.raises(SnapshotError, match="checksum"):
        SemanticVoxelMap.from_bytes(bytes(flipped))
    with pytest.raises(SnapshotError, match="truncated|checksum"):
        SemanticVoxelMap.from_bytes(bytes(data[: len(data) - 100]))
    with pytest.raises(SnapshotError, match="not a matmap"):
        SemanticVoxelMap.from_bytes(b"PK\x03\x04 a zip file, not a map")
    newer = bytearray(data)
    struct.pack_into("<I", newer, len(MAGIC), 99)
    with pytest.raises(SnapshotError, match="newer"):
        SemanticVoxelMap.from_bytes(bytes(newer))
    bad = tmp_path / "bad.map"
    bad.write_bytes(bytes(flipped))
    with pytest.raises(SnapshotError, match="bad.map"):
        SemanticVoxelMap.load(bad)
    with pytest.raises(SnapshotError, match="does not exist"):
        SemanticVoxelMap.load(tmp_path / "missing.map")


def test_failed_save_keeps_previous_snapshot(filled_map, tmp_path, monkeypatch):
    path = tmp_path / "a.map"
    filled_map.save(path)
    before = path.read_bytes()
    import matmap.mapper.persistence as persistence

    def boom(*a, **k):
        raise OSError("disk full")
    monkeypatch.setattr(persistence.os, "fsync", boom)
    filled_map.integrate_points(np.array([[9.0, 9.0, 9.0]]), np.full((1, 23), 1 / 23, np.float32))
    with pytest.raises(OSError, match="disk full"):
        filled_map.save(path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["a.map"]


def test_export_ply_has_label_confidence_and_colour(filled_map, tmp_path):
    import open3d as o3d
    path = tmp_path / "map.ply"
    n = filled_map.export_ply(path)
    assert n == len(filled_map)
    pc = o3d.t.io.read_point_cloud(str(path))
    assert pc.point.positions.shape[0] == n
    v = filled_map.voxel_arrays()
    order = np.lexsort(v.centers.T)
    got = pc.point.positions.numpy()
    gorder = np.lexsort(got.T)
    np.testing.assert_allclose(got[gorder], v.centers[order], atol=1e-6)
    np.testing.assert_array_equal(pc.point.label.numpy().ravel()[gorder], v.labels[order])
    np.testing.assert_allclose(pc.point.confidence.numpy().ravel()[gorder], v.confidence[order], atol=1e-6)
    np.testing.assert_array_equal(pc.point.rgb_red.numpy().ravel()[gorder], v.colors[order, 0])
    from matmap.mapper.classes import MINC_PALETTE
    np.testing.assert_array_equal(pc.point.colors.numpy()[gorder], np.array(MINC_PALETTE, np.uint8)[v.labels[order]])
