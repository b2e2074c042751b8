"""Snapshot round trip, atomic save, rejection of corrupt/foreign/newer files, PLY export."""
import struct

import numpy as np
import pytest

from matmap.mapper.classes import MINC_CLASSES
from matmap.mapper.io import write_points_ply
from matmap.mapper.persistence import MAGIC, SnapshotError, load_map, map_from_bytes, map_to_bytes, save_map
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
    save_map(filled_map, path)
    assert [p.name for p in path.parent.iterdir()] == ["a.map"]  # no temp file left behind
    loaded = load_map(path)
    for name in ("slab_x", "slab_start", "yz", "logp", "color", "count", "block_keys", "block_count"):
        a, b = getattr(filled_map.store, name), getattr(loaded.store, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name
    assert loaded.class_names == filled_map.class_names and loaded.codec == filled_map.codec
    assert (loaded.voxel_size_m, loaded.probability_floor, loaded.measurement_confidence, loaded.max_voxels,
            loaded.frames) == (0.05, 2e-3, 0.8, 50000, 3)
    q1 = filled_map.query_sphere([0, 0, 0], 1.0)
    q2 = loaded.query_sphere([0, 0, 0], 1.0)
    assert q1 == q2
    assert map_to_bytes(map_from_bytes(map_to_bytes(filled_map))) == map_to_bytes(filled_map)
    # a loaded map keeps fusing like the original
    pts = np.array([[0.1, 0.1, 0.1]])
    pr = np.full((1, 23), 1 / 23, np.float32)
    filled_map.integrate_points(pts, pr)
    loaded.integrate_points(pts, pr)
    assert map_to_bytes(filled_map) == map_to_bytes(loaded)


def test_corrupt_truncated_foreign_and_newer_files_are_rejected(filled_map, tmp_path):
    data = bytearray(map_to_bytes(filled_map))
    flipped = bytearray(data)
    flipped[len(flipped) // 2] ^= 0xFF
    with pytest.raises(SnapshotError, match="checksum"):
        map_from_bytes(bytes(flipped))
    with pytest.raises(SnapshotError, match="truncated|checksum"):
        map_from_bytes(bytes(data[: len(data) - 100]))
    with pytest.raises(SnapshotError, match="not a matmap"):
        map_from_bytes(b"PK\x03\x04 a zip file, not a map")
    newer = bytearray(data)
    struct.pack_into("<I", newer, len(MAGIC), 99)
    with pytest.raises(SnapshotError, match="newer"):
        map_from_bytes(bytes(newer))
    bad = tmp_path / "bad.map"
    bad.write_bytes(bytes(flipped))
    with pytest.raises(SnapshotError, match="bad.map"):
        load_map(bad)
    with pytest.raises(SnapshotError, match="does not exist"):
        load_map(tmp_path / "missing.map")


def test_failed_save_keeps_previous_snapshot(filled_map, tmp_path, monkeypatch):
    path = tmp_path / "a.map"
    save_map(filled_map, path)
    before = path.read_bytes()
    import matmap.mapper.io as mapper_io

    def boom(*a, **k):
        raise OSError("disk full")
    monkeypatch.setattr(mapper_io.os, "fsync", boom)
    filled_map.integrate_points(np.array([[9.0, 9.0, 9.0]]), np.full((1, 23), 1 / 23, np.float32))
    with pytest.raises(OSError, match="disk full"):
        save_map(filled_map, path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["a.map"]


def test_export_ply_has_label_confidence_and_colour(filled_map, tmp_path):
    import open3d as o3d
    path = tmp_path / "map.ply"
    n = write_points_ply(filled_map, path)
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
